# OptiTrack Motive over NatNet (3.0-4.2): markers on the cable, ordered into the control points by the
# tracker. Every key and its valid range: plugins/perception/optitrack.py (OptiTrackConfig);
# the protocol: docs/natnet.md. The emulator: `dloctl mocap serve`.
name: optitrack
params:
  server_address: 127.0.0.1      # the Motive computer
  local_interface: 127.0.0.1     # this computer's address on the mocap network
  command_port: 1510
  transport: auto                # auto (what Motive announces), multicast or unicast
  natnet_version: auto           # or 3.0, 3.1, 4.0, 4.1, 4.2
  markers: unlabeled             # unlabeled, labeled or marker_set (then marker_set: NAME)
  # mocap -> world: p_world = R p_mocap + t; this R maps Motive's y-up to the world's z-up
  rotation: [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]
  translation_m: [0.0, 0.0, 0.0]
  stale_timeout_s: 0.25
