"""Deployed ONNX graphs: load, convert to torch, score on onnxruntime."""
