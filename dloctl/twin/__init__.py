"""A digital twin of the cell: simulated Franka arms (franky-sim), the true cable, a Motive emulator and Net F/T emulators on loopback; and calibration."""
