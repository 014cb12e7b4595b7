calibration_frames: 512
per_channel: true
calibrate_method: MinMax
seed: 0
