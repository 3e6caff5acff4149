"""Deployment: the exported policy and the real-time controller.

Export to ONNX and TorchScript with a manifest (`export`) and the one-step controller that a real
hand calls at 50 Hz (`controller`). May import every room below it (`sim`, `sense`, `task`,
`learn.config`, `learn.networks`, `learn.evaluate`), never the trainer.
"""
