"""The DBStereo network in PyTorch: every module here may import torch. One stage per module
(trunk, cost volume, aggregation, regression, upsampling, refinement, local search), the model
that composes them and owns its loss, and the plain-tensor ONNX export."""
