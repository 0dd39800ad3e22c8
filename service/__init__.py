"""The runtime: the onnxruntime depth engine and the HTTP service. Never imports torch."""
