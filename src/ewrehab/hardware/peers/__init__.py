"""Simulated peers that speak the devices' real protocols on a real socket or bus: an ATI Net F/T
RDT emulator, CiA 402 drive nodes on CANopen, and LSL outlets of the virtual subject. They let a
setup (and the tests) run the hardware backends end to end without the devices."""
