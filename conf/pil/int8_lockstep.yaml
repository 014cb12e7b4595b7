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
