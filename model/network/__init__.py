"""The CloSET network: PointNet++ encoders with cached indices, decoders, full model."""
