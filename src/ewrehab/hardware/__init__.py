"""Hardware backends behind small interfaces (:mod:`.base`): sEMG, force sensor, drives, e-stop.
``sim`` implements all four from the MuJoCo plant and the virtual subject. Knows no controller."""
