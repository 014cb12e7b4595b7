precision: int8
mode: lockstep
episodes: 10
deterministic: false
sigma: 0.2
seed: 1234
realtime_hz: 5.0
