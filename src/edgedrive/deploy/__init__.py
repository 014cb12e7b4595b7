"""From trained models to edge bundles: ONNX export, the fp32 reference dataset, post-training quantization, signed bundles."""
