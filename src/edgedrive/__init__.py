"""edgedrive: a DRL driver trained, quantized and proven on an emulated Raspberry Pi."""

__version__ = "0.1.0"
