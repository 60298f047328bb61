"""dbstereo HTTP service: FastAPI + onnxruntime, no torch."""
