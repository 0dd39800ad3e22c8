"""The runtime: onnxruntime depth engine (and, later, the HTTP service). Never imports torch."""
