"""int8 deploy model for phones: onnxruntime's static QDQ quantisation of the convolutions.

``quantize_int8(float_model, output)`` runs ``onnxruntime.quantization.quantize_static`` on a
deploy-pipeline export: QuantFormat.QDQ (QuantizeLinear / DequantizeLinear pairs, standard
ONNX operators; onnxruntime fuses them into int8 kernels when the session starts), weights int8
symmetric per output channel, activations uint8 asymmetric (the u8 x s8 products of x86 VNNI
and ARM dot-product kernels), MinMax ranges calibrated on ``calibration_pairs`` target-domain
pairs (``PhoneStereo("train")``, ``PhoneCalibrationReader``). ``QUANTIZED_OPS`` are the
convolutions and the ops between them (leaky ReLU, the decoder's Concat, the Add of the split
iconv layers, the Slice / DepthToSpace / Split of the subpixel deconvolutions and of the two
views), so that int8 tensors flow from one convolution to the next without a
DequantizeLinear / QuantizeLinear round trip. The preprocessing, both Resizes, the
correlation (a MatMul, Pad, Reshape, Slice chain on conv2's features), the last convolution
(``predict_flow1``: as uint8 its range of some 60 px would be cut into 0.25 px steps) and the
final scaling stay float32 (``float_nodes``). (Keeping conv1, on 3 channels, float as well
was tried: its int8 kernel is slower, but the layout changes around a float conv1 cost as much.)
The export is made with ``fold_weights=True`` so that the quantiser sees every
convolution weight as an initializer and quantises it per channel (``zole.onnx.optimize``).

``evaluate_quantization``: the EPE of both models on
``PhoneStereo("test")`` against ``PhoneGroundTruth("test")`` and their median latency.
"""
from __future__ import annotations

import json
import logging
import statistics
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import onnx
from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                      QuantType, quantize_static)

from zole.data import PhoneStereo
from zole.data.phone import PhoneGroundTruth
from zole.io import atomic_write
from zole.metrics import epe
from zole.onnx.export import DEFAULT_CALIBRATION_PAIRS
from zole.onnx.pipeline import DEPLOY_NODE_PREFIX
from zole.onnx_runtime import (DEPLOY_INPUTS, GRAPH_DEPLOY, META_GRAPH, META_QUANTIZATION,
                               RAW_OUTPUT, StereoSession)

__all__ = ["DEFAULT_CALIBRATION_PAIRS", "QUANTIZED_OPS", "PhoneCalibrationReader",
           "float_nodes", "quantize_int8", "evaluate_quantization"]

# TorchScript names the correlation's nodes after the model attribute ``corr``.
CORRELATION_SCOPE = "/corr/"
QUANTIZED_OPS = ("Conv", "LeakyRelu", "Concat", "Add", "Slice", "DepthToSpace", "Split")


class PhoneCalibrationReader(CalibrationDataReader):
    """Feeds ``num_pairs`` PhoneStereo("train") pairs (uint8 1 x H x W x 3) to the calibrator."""

    def __init__(self, num_pairs: int = DEFAULT_CALIBRATION_PAIRS, **phone_options):
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, int) or num_pairs < 1:
            raise ValueError(f"calibration needs at least 1 pair, got {num_pairs!r}")
        self.dataset = PhoneStereo("train", num_pairs=num_pairs, **phone_options)
        self.index = 0

    def get_next(self) -> Optional[Dict[str, np.ndarray]]:
        if self.index >= len(self.dataset):
            return None
        sample = self.dataset[self.index]
        self.index += 1
        return {DEPLOY_INPUTS[0]: sample["left"][None], DEPLOY_INPUTS[1]: sample["right"][None]}

    def rewind(self) -> None:
        self.index = 0


class _NoPreprocessingAdvice(logging.Filter):
    """Drops quantize_static's advice to run its shape-inference pre-processing: the export
    already has every shape the quantiser needs (its own notice, not a problem of ours)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "pre-processing before quantization" not in record.getMessage()


def _metadata(model: onnx.ModelProto) -> Dict[str, str]:
    return {prop.key: prop.value for prop in model.metadata_props}


def float_nodes(model: onnx.ModelProto) -> List[str]:
    """Nodes kept float32: the deploy pipeline's own (``deploy/``), the correlation's
    (``/corr/``) and the one producing ``predict_flow1``."""
    return [node.name for node in model.graph.node
            if node.name.startswith((DEPLOY_NODE_PREFIX, CORRELATION_SCOPE))
            or RAW_OUTPUT in node.output]


def quantize_int8(float_model, output, calibration_pairs: int = DEFAULT_CALIBRATION_PAIRS,
                  op_types=QUANTIZED_OPS, **phone_options) -> Path:
    """Write the int8 QDQ model of the float deploy model ``float_model`` to ``output``
    (atomically), its metadata_props kept and ``zole.quantization`` describing the recipe.
    ``op_types``: the ONNX ops quantised (default ``QUANTIZED_OPS``)."""
    float_model, output = Path(float_model), Path(output)
    source = onnx.load(str(float_model))
    props = _metadata(source)
    if props.get(META_GRAPH) != GRAPH_DEPLOY:
        raise ValueError(f"{float_model}: int8 quantisation takes the deploy pipeline "
                         f"({META_GRAPH} = {GRAPH_DEPLOY!r}), got {props.get(META_GRAPH)!r}; "
                         "export without --raw")
    reader = PhoneCalibrationReader(calibration_pairs, **phone_options)
    with tempfile.TemporaryDirectory(prefix="zole_quantize_") as folder:
        quantized_path = Path(folder) / "int8.onnx"
        advice = _NoPreprocessingAdvice()
        logging.getLogger().addFilter(advice)
        try:
            quantize_static(str(float_model), str(quantized_path), reader,
                            quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax,
                            op_types_to_quantize=list(op_types),
                            nodes_to_exclude=float_nodes(source))
        finally:
            logging.getLogger().removeFilter(advice)
        quantized = onnx.load(str(quantized_path))
    recipe = {"method": "onnxruntime.quantization.quantize_static", "format": "QDQ",
              "weights": "int8 symmetric, per output channel", "activations": "uint8 asymmetric",
              "calibration": f"MinMax on {calibration_pairs} PhoneStereo('train') pairs",
              "quantized_ops": list(op_types), "float_nodes": "deploy/*, /corr/*, predict_flow1"}
    kept = [prop for prop in source.metadata_props if prop.key != META_QUANTIZATION]
    del quantized.metadata_props[:]
    quantized.metadata_props.extend(kept)
    quantized.metadata_props.add(key=META_QUANTIZATION, value=json.dumps(recipe, sort_keys=True))
    onnx.checker.check_model(quantized)
    with atomic_write(output) as temporary:
        onnx.save(quantized, str(temporary))
    return output


def evaluate_quantization(float_model, int8_model, num_pairs: Optional[int] = None,
                          threads: int = 1, **phone_options) -> Dict[str, float]:
    """EPE (px, mean over pairs of the per-pair EPE) and median latency (s, wall) of both models
    on ``num_pairs`` (default all) PhoneStereo("test") pairs with PhoneGroundTruth("test");
    ``phone_options``: PhoneStereo's size options (height, width, ...)."""
    dataset = PhoneStereo("test", num_pairs=num_pairs, **phone_options)
    truth = PhoneGroundTruth.for_dataset(dataset)
    sessions = {"float32": StereoSession(float_model, threads=threads),
                "int8": StereoSession(int8_model, threads=threads)}
    errors = {name: [] for name in sessions}
    seconds = {name: [] for name in sessions}
    for index in range(len(dataset)):
        sample, disparity = dataset[index], truth[index]
        for name, session in sessions.items():
            start = time.perf_counter()
            predicted = session.run(sample["left"], sample["right"])
            seconds[name].append(time.perf_counter() - start)
            errors[name].append(epe(predicted, disparity))
    result = {"pairs": float(len(dataset))}
    for name in sessions:
        result[f"epe_{name}"] = float(np.mean(errors[name]))
        result[f"seconds_{name}"] = statistics.median(seconds[name])
    return result
