opset: 17
parity_frames: 64
parity_atol: 1.0e-05
