"""NatNet (OptiTrack Motive) protocol: codec, client and an emulator of the server.

- :mod:`dloctl.natnet.protocol`: the pure decoder and encoder (``decode`` / ``encode``, the message
  dataclasses, ``NatNetError``) for NatNet 3.0, 3.1, 4.0, 4.1 and 4.2;
- :mod:`dloctl.natnet.client`: ``NatNetClient`` (command and data channels, receiver thread);
- :mod:`dloctl.natnet.server`: ``MotiveEmulator`` (a NatNet server in-process, with faults);
- :mod:`dloctl.commands.mocap` (the commands layer): ``dloctl mocap serve`` and ``dloctl capture-target``.

Nothing is imported here, so ``import dloctl.natnet`` stays free of numpy and sockets.
The protocol as implemented: ``docs/natnet.md``.
"""

__all__: list[str] = []
