"""Export to TorchScript and ONNX bundles."""
