"""tp-plugin: TimePillars and its baselines, from config to a DLA-deployable ONNX graph."""

__version__ = "0.1.0"
