"""ewrehab: intention fusion and compliant control for an elbow-wrist rehabilitation robot.

The package mirrors the signal pipeline; imports point one way, down it:
``sensing`` -> ``fusion`` -> (later) ``control`` -> ``runtime``; ``subject`` simulates
the person; ``experiments`` and ``cli`` sit on top.
"""

__version__ = "0.1.0"
