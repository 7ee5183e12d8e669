"""ONNX files as models: the ``onnx`` model entry (:mod:`robustseg.models.onnx.entry`).

A deployed ONNX graph is loaded as data (:mod:`~robustseg.models.onnx.graph_file`), its input
convention described (:mod:`~robustseg.models.onnx.convention`), converted to a torch module
for gradients (:mod:`~robustseg.models.onnx.to_torch`), checked against onnxruntime
(:mod:`~robustseg.models.onnx.parity`) and, optionally, scored on onnxruntime itself
(:mod:`~robustseg.models.onnx.runtime`). onnx, onnxruntime and onnx2torch are imported only
when a model is built (``pip install "robustseg[onnx]"``); this package imports nothing heavy.
"""
