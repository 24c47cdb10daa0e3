"""Deployment: the actor exported (TorchScript, ONNX), the on-board runner, shipping a policy."""
