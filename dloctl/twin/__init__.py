"""A digital twin of the cell: simulated Franka arms (franky-sim), the true cable, a Motive emulator and Net F/T emulators on loopback; and calibration.

Modules: :mod:`~dloctl.twin.handeye` (AX = YB, pure), :mod:`~dloctl.twin.truth` (the cell's frames),
:mod:`~dloctl.twin.ik`, :mod:`~dloctl.twin.arms` (franky-sim servers, wire faults and wrenches),
:mod:`~dloctl.twin.mocap` (rigid bodies on the Motive stream), :mod:`~dloctl.twin.cell` (the twin),
:mod:`~dloctl.twin.cli` (``dloctl twin``), :mod:`~dloctl.twin.calibrate` (``dloctl calibrate``),
:mod:`~dloctl.twin.process` (the twin as a subprocess). See docs/twin.md.
"""
