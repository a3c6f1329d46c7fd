"""The learned optical flow: training data from the simulators' exact flow, the network, its
training and its ONNX export (``python -m drp_models.flow``; docs/atomic.md).

The trained network ships as ``drp_envs/atomic/weights/flow.onnx`` and runs in
:class:`drp_envs.atomic.LearnedFlow` without torch.
"""
