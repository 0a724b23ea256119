"""Export to bundles: ONNX graphs with torch.export (and optionally TorchScript) twins."""
