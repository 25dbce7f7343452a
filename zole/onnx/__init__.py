"""ONNX: export of DispNetC/DispNetS (bare network or the whole deploy pipeline), weights read
back into a state_dict, and int8 quantisation for phones.

Inference with onnxruntime needs no PyTorch and lives apart, in ``zole.onnx_runtime``; this
package imports torch (``import onnx`` inside it is always the onnx package: absolute imports).
"""
