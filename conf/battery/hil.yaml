# Hardware in the loop: a few bi-arm trials, each against its own digital twin of the cell (`dloctl twin`:
# franky-sim FR3 arms on libfranka's protocol, the true cable, Motive over NatNet, on loopback), run as on
# a real cell: robot=franka, perception=optitrack, clock=realtime, the twin's attainable target for the
# seed (task.target=file), one trial at a time. The report adds what only a real-time run has: period
# jitter, overruns, mocap and command latency, the skew between the arms' commands, libfranka's success
# rate. franky-sim runs well below real time on a small machine, so the loop's wall-clock limits are
# long (docs/twin.md). Needs franky-control and franky-sim (both in the dev extra).
description: hardware in the loop, bi-arm trials against the digital twin (franky-sim arms, Motive over NatNet), real time
kind: seeds
twin: true
overrides:
  - task=biarm
  - ui=none
  - record=none
  - task.timeout_s=300
  - task.stall_s=60
  - task.max_iterations=30000
objects: [steel_cable]
twin_args: [--record-sends]  # the twin writes its Motive send stamps (benchmarks/bench_hil.py compares)
seeds: [6, 7, 8]
