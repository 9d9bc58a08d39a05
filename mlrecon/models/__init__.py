"""Network definitions and shipped ONNX weights."""
