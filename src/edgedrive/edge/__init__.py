"""What runs on the Pi: numpy, onnxruntime and the standard library only."""
