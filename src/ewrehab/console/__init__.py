"""The operator console: a local web app for the robot's touch screen (patients, session set-up,
live view with e-stop, rating, history), served by ``ewrehab console``. The session runs in its
own process (:mod:`ewrehab.runtime.worker`); see :mod:`.app`."""
