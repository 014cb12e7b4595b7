precision: int8
mode: lockstep
episodes: 10
deterministic: false
sigma: 0.2
seed: 1234
realtime_hz: 5.0
# pil_realtime: real-time mode at each rate. 5 Hz is the policy rate (the simulated world in real time,
# 200 ms per step); the faster ticks run the world faster than the wall clock, i.e. tighter deadlines
# (50 and 20 ms), to show where the emulated edge starts missing them.
realtime_episodes: 3
realtime_rates_hz: [5.0, 20.0, 50.0]
# Real-time mode's fail-safe: without a fresh answer for safe_after_ms (two policy periods at 5 Hz) the car
# brakes with the steering straight (the safe action); without any answer for abort_after_s the edge is
# lost and the episode fails (outcome edge_lost).
safe_after_ms: 400.0
abort_after_s: 10.0
# pil_realtime's stall trial: one more real-time episode at stall_rate_hz in which the edge process is frozen
# (SIGSTOP) for stall_s, stall_after_s into the episode: what the fail-safe does (0 s disables it).
stall_rate_hz: 5.0
stall_after_s: 20.0
stall_s: 2.0
