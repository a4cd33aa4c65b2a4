"""Training side of the project: networks, losses, data, training, ONNX export (torch allowed here)."""
