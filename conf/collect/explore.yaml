{frames: 12000, shard_size: 1000, seed: 0, offset_amplitude_m: 2.0, speed_low_kmh: 12.0,
  speed_high_kmh: 38.0, random_action_prob: 0.05, steer_noise: 0.15}
