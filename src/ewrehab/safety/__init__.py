"""The safety supervisor (:mod:`.supervisor`) and its validated limits (:mod:`.limits`). Imports
nothing from control, fusion or hardware; only the runtime imports it."""
