"""Trained policies: who may read or start from them, publishing, and acting with their
exported ONNX file (inference.py)."""
