"""The runtime: the loop clock (:mod:`.clock`), the session state machine (:mod:`.state`), the
validated configuration (:mod:`.config`), the live-view snapshot (:mod:`.snapshot`) and the
session tick (:mod:`.session`). Uses control, fusion, safety, hardware and storage; imports
nothing from experiments or the console."""
