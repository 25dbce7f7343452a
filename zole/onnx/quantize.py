"""int8 deploy model for phones: static QDQ quantisation, calibrated and checked on the target
domain.

``quantize_int8(float_model, output)`` quantises a deploy-pipeline export (made with
``fold_weights=True``, so that every convolution weight is an initializer the quantiser can
quantise per output channel, ``zole.onnx.optimize``) in two steps:

1. ``calibrate``: the activation ranges over ``calibration_pairs`` target-domain pairs
   (``calibration_reader``: the user's own pairs from ``calibration_dir``, at the size the
   model will run at, or ``PhoneStereo("train")``) by ``DEFAULT_CALIBRATION``, chosen by
   measurement (``docs/int8.md``): MinMax ranges are set by a few outlying activations; the
   99.999th percentile of each activation's histogram keeps the step small where the values
   are (the 99.5th already clips too much).
2. ``quantize_with_ranges``: onnxruntime's QDQ quantiser (QuantizeLinear / DequantizeLinear
   pairs, standard ONNX; onnxruntime fuses them into QLinearConv, QLinearMatMul,
   QLinearConcat, QLinearLeakyRelu, ... when the session starts), weights int8 symmetric per
   output channel, activations uint8 asymmetric (the u8 x s8 products of x86 and ARM
   dot-product kernels), on ``QUANTIZED_OPS``: the convolutions, the ops between them (leaky
   ReLU, the decoder's Concat, the Add of the split iconv layers, the Slice / DepthToSpace /
   Split of the subpixel deconvolutions) and the correlation (its MatMul and the Pad,
   Reshape, Slice, Transpose of its band), so that int8 tensors flow from conv2 to
   predict_flow1 without float round trips. Float32 stay the deploy pipeline's own nodes
   (preprocessing, both Resizes, the final scaling), the last convolution (``predict_flow1``)
   and ``DEFAULT_FLOAT_LAYERS``, the layers whose quantisation costs the most EPE by the
   per-layer ``sensitivity_sweep``. Before quantising, ``align_symmetric_int8_convs``
   (``zole.onnx.optimize``) gives the Convs to be quantised the channel counts of MLAS's
   symmetric int8 convolution (zero channels: conv3's 97 inputs to 100, iconv1's 8 and the
   predict_flow layers' 1 outputs to 16), which runs them twice as fast as its im2col GEMM,
   with the same integer sums. ``integer_data_movement`` then removes the float round
   trips the quantiser leaves and onnxruntime does not (the correlation's Pad).

``int8_accuracy`` measures a model as ``tools/evaluate.py --model`` does (the EPE on any
dataset of ``zole.data.factory``); ``benchmarks/bench_onnx.py`` prints the EPE change on the
phone and synthetic test splits and the speed-up, ``--int8-study`` the calibration comparison
and the sweep.
"""
from __future__ import annotations

import contextlib
import functools
import io
import json
import tempfile
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import onnx
from onnx import helper, numpy_helper
from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantType,
                                      create_calibrator)
from onnxruntime.quantization.calibrate import TensorsData
from onnxruntime.quantization.qdq_quantizer import QDQQuantizer
from onnxruntime.quantization.quant_utils import load_model_with_shape_infer

from zole.data import InMemoryCache, PhoneFolder, PhoneStereo
from zole.data.factory import evaluation_data
from zole.io import atomic_write
from zole.onnx.export import DEFAULT_CALIBRATION_PAIRS, DEFAULT_FLOAT_LAYERS
from zole.onnx.optimize import align_symmetric_int8_convs, consumers_of
from zole.onnx.pipeline import DEPLOY_NODE_PREFIX
from zole.onnx_runtime import (CALIBRATION_SIZE, DEPLOY_INPUTS, GRAPH_DEPLOY, META_GRAPH,
                               META_QUANTIZATION, RAW_OUTPUT, StereoSession)

__all__ = ["DEFAULT_CALIBRATION_PAIRS", "QUANTIZED_OPS", "CALIBRATION_METHODS",
           "DEFAULT_CALIBRATION", "DEFAULT_FLOAT_LAYERS", "CalibrationReader",
           "PhoneCalibrationReader", "calibration_reader",
           "float_nodes", "quantizable_layers", "integer_data_movement", "calibrate",
           "quantize_with_ranges", "quantize_int8", "int8_accuracy", "pair_errors", "pooled_epe",
           "calibration_margin", "choose_calibration", "CALIBRATION_CONFIDENCE",
           "sensitivity_sweep"]

QUANTIZED_OPS = ("Conv", "LeakyRelu", "Concat", "Add", "Slice", "DepthToSpace", "Split",
                 "MatMul", "Pad", "Reshape", "Transpose")
# onnxruntime's calibrators by the name the recipe uses. "percentile" keeps 99.999% of each
# activation's histogram (onnxruntime's default; "percentile:P" keeps P%), Entropy minimises
# the KL divergence of the 128-bin quantised histogram (TensorRT's method).
CALIBRATION_METHODS = {"minmax": CalibrationMethod.MinMax,
                       "percentile": CalibrationMethod.Percentile,
                       "entropy": CalibrationMethod.Entropy}
# Chosen by measurement (docs/int8.md, ``benchmarks/bench_onnx.py --int8-study``): of MinMax,
# Entropy and the 99.5th .. 99.999th percentiles, the one whose EPE was closest to float32 on 192
# PhoneStereo("val") pairs. For the 53.7k model (shipped 18 Dec 2026, 11:45-15:20 UTC) that is
# the 99.999th, onnxruntime's default percentile (-0.018 px; the 99.99th, the 35.7k model's
# choice, +0.024; the 99.9th, the earlier models', -0.046; MinMax +0.058; the 99.5th +0.554).
# On the 65.7k model shipped since, the 99.99th is closer by 0.003 px (+0.013 against +0.016;
# test +0.011 against +0.004), a margin below what 192 pairs resolve, so the default stays.
# Since then the rule is ``choose_calibration``: the closest method replaces the default only
# where the val pairs resolve its margin (a paired bootstrap interval at
# ``CALIBRATION_CONFIDENCE`` below zero), so that the default no longer follows noise. Its first
# run (the 65.7k model, 18 Dec 20:33 UTC, on an Intel Xeon with AVX-512 VNNI, where the same
# models measure closer to float32 than on the AVX2 EPYC): the default +0.006 px on val, the
# 99.99th -0.007, |margin| +0.001 (-0.015 .. +0.014): the default is the closest and stays.
DEFAULT_CALIBRATION = "percentile"
CALIBRATION_CONFIDENCE = 0.95


def _check_pair_count(num_pairs) -> None:
    if isinstance(num_pairs, bool) or not isinstance(num_pairs, int) or num_pairs < 1:
        raise ValueError(f"calibration needs at least 1 pair, got {num_pairs!r}")


class CalibrationReader(CalibrationDataReader):
    """Feeds the first ``num_pairs`` pairs of ``dataset`` (samples with uint8 H x W x 3
    ``left`` / ``right``, any ``zole.data`` dataset) to the calibrator, 1 x H x W x 3 each,
    at the size they have: calibrate on pairs of the size the model will run at, since the
    flow-carrying activations scale with the disparities (``docs/int8.md``)."""

    def __init__(self, dataset, num_pairs: Optional[int] = None):
        if num_pairs is not None:
            _check_pair_count(num_pairs)
        if len(dataset) == 0:
            raise ValueError("calibration needs at least 1 pair; the calibration data is empty")
        self.dataset = dataset
        self.count = len(dataset) if num_pairs is None else min(num_pairs, len(dataset))
        self.index = 0
        self.largest: Optional[Tuple[int, int]] = None  # (H, W) of the largest pair fed

    def get_next(self) -> Optional[Dict[str, np.ndarray]]:
        if self.index >= self.count:
            return None
        sample = self.dataset[self.index]
        self.index += 1
        size = tuple(int(n) for n in sample["left"].shape[:2])
        if self.largest is None or size[0] * size[1] > self.largest[0] * self.largest[1]:
            self.largest = size
        return {DEPLOY_INPUTS[0]: np.ascontiguousarray(sample["left"])[None],
                DEPLOY_INPUTS[1]: np.ascontiguousarray(sample["right"])[None]}

    def rewind(self) -> None:
        self.index = 0


class PhoneCalibrationReader(CalibrationReader):
    """``num_pairs`` PhoneStereo("train") pairs (the default calibration data)."""

    def __init__(self, num_pairs: int = DEFAULT_CALIBRATION_PAIRS, **phone_options):
        _check_pair_count(num_pairs)
        super().__init__(PhoneStereo("train", num_pairs=num_pairs, **phone_options), num_pairs)


def calibration_reader(calibration_pairs: int = DEFAULT_CALIBRATION_PAIRS,
                       calibration_dir=None, **phone_options) -> CalibrationReader:
    """The calibration data: the first ``calibration_pairs`` pairs of the folder
    ``calibration_dir`` (``zole.data.PhoneFolder`` layouts: ``left/`` + ``right/``, or
    ``NAME_L`` / ``NAME_R``; a user's own camera pairs, at the size they will be run at), or
    PhoneStereo("train") pairs when it is None."""
    if calibration_dir is None:
        return PhoneCalibrationReader(calibration_pairs, **phone_options)
    if phone_options:
        raise ValueError(f"PhoneStereo options {sorted(phone_options)} do not apply to a "
                         "calibration folder")
    return CalibrationReader(PhoneFolder(calibration_dir), calibration_pairs)


def _calibration_label(reader: CalibrationReader, calibration_dir) -> str:
    """What the recipe says the model was calibrated on (after ``calibrate`` read ``reader``)."""
    if calibration_dir is not None:
        return f"{reader.count} pairs of {Path(calibration_dir).name}/"
    height, width = reader.largest  # PhoneStereo pairs are all of one size
    return f"{reader.count} PhoneStereo('train') pairs of {height}x{width}"


def _metadata(model: onnx.ModelProto) -> Dict[str, str]:
    return {prop.key: prop.value for prop in model.metadata_props}


def _scope(node: onnx.NodeProto) -> Optional[str]:
    """The first scope of a network node's name (``/conv3/Conv`` -> ``conv3``), None outside one."""
    parts = node.name.split("/")
    return parts[1] if len(parts) > 2 and not parts[0] else None


def _scope_layers(model: onnx.ModelProto) -> Dict[str, str]:
    """The layer (Caffe name) of every node scope. A scope is its layer's name, but a module
    called twice (conv1 and conv2, once per view) gets a second scope (``conv1_1``): a scope's
    layer is therefore read from the weight its Conv reads (``conv1.weight``, or a rearranged
    ``conv1.weight/space_to_depth``), the scope's own name where its Conv reads none."""
    layers: Dict[str, str] = {}
    for node in model.graph.node:
        scope = _scope(node)
        if scope is None:
            continue
        if node.op_type == "Conv" and len(node.input) > 1 and ".weight" in node.input[1]:
            layers[scope] = node.input[1].split(".weight")[0]
        else:
            layers.setdefault(scope, scope)
    return layers


def quantizable_layers(model: onnx.ModelProto) -> List[str]:
    """The network's layers by their Caffe name, in graph order (``_scope_layers``: the
    rewritten ``/Convolution10/Conv/blocked/...`` and ``/deconv5/ConvTranspose/subpixel/...``
    count as their layer, both views' ``/conv1/`` and ``/conv1_1/`` as conv1) of every Conv and
    MatMul (``corr``), except the one that makes ``predict_flow1``, which stays float32."""
    scopes = _scope_layers(model)
    layers: List[str] = []
    for node in model.graph.node:
        scope = _scope(node)
        if node.op_type in ("Conv", "MatMul") and scope is not None and RAW_OUTPUT not in node.output:
            layer = scopes[scope]
            if layer not in layers:
                layers.append(layer)
    return layers


def float_nodes(model: onnx.ModelProto, float_layers: Iterable[str] = ()) -> List[str]:
    """Nodes kept float32: the deploy pipeline's own (``deploy/``), the one producing
    ``predict_flow1`` (as uint8 its range of some 60 px would be cut into 0.25 px steps) and
    every node of the layers ``float_layers`` (their scopes, ``_scope_layers``)."""
    scopes, wanted = _scope_layers(model), set(float_layers)
    return [node.name for node in model.graph.node
            if node.name.startswith(DEPLOY_NODE_PREFIX) or RAW_OUTPUT in node.output
            or scopes.get(_scope(node)) in wanted]


def _check_float_layers(model: onnx.ModelProto, float_layers: Sequence[str]) -> None:
    known = quantizable_layers(model)
    unknown = [layer for layer in float_layers if layer not in known]
    if unknown:
        raise ValueError(f"float layers {unknown} are not layers of this network; its "
                         f"quantisable layers are {', '.join(known)}")


def _check_deploy(path: Path, model: onnx.ModelProto) -> None:
    graph = _metadata(model).get(META_GRAPH)
    if graph != GRAPH_DEPLOY:
        raise ValueError(f"{path}: int8 quantisation takes the deploy pipeline "
                         f"({META_GRAPH} = {GRAPH_DEPLOY!r}), got {graph!r}; export without --raw")


def integer_data_movement(model: onnx.ModelProto) -> Dict[str, int]:
    """Rewrite the quantised graph in place so that int8 tensors stay int8 where the
    quantiser leaves a float round trip onnxruntime does not remove by itself:

    - ``DequantizeLinear -> Pad -> QuantizeLinear`` with one scale and zero point on both
      sides (the quantiser shares them through a Pad) becomes a Pad of the uint8 tensor whose
      fill is the zero point, the integer image of 0.0: exact. The correlation's skew Pad
      copies the whole correlation matrix; in float32 it was 10% of the int8 run at 768 px.
    - a ``Shape`` of a DequantizeLinear's output reads the quantised tensor instead (same
      shape): otherwise onnxruntime gives the Shape its own copy of the DequantizeLinear and
      dequantises the whole correlation matrix only to read its shape.
    - ``DequantizeLinear -> Div (or Mul) by a positive number -> QuantizeLinear`` (the
      correlation's division by its channel count) goes: the readers of the QuantizeLinear
      dequantise the first tensor with its zero point and its scale divided (multiplied) by
      the number, which is the float value the Div computed, without the second rounding.
      On the correlation's 81 x H x W output that round trip took 2.7% of the int8 run.

    onnxruntime then drops the Q/DQ pairs around the Reshape, Slice and Transpose between them
    (its QDQ propagation). Returns how many nodes of each kind were rewritten."""
    producers = {out: node for node in model.graph.node for out in node.output}
    consumers = consumers_of(model)
    dropped, counts = set(), {"Pad": 0, "Shape": 0, "Div": 0, "Mul": 0}
    for node in model.graph.node:
        source = producers.get(node.input[0]) if node.input else None
        if source is None or source.op_type != "DequantizeLinear":
            continue
        if node.op_type == "Shape":
            node.input[0] = source.input[0]
            counts["Shape"] += 1
            continue
        users = consumers.get(node.output[0], [])
        if node.op_type in ("Div", "Mul"):
            if _fold_scaling(model, node, source, users, producers, consumers):
                dropped.update((node.name, users[0].name))
                counts[node.op_type] += 1
            continue
        mode = next((helper.get_attribute_value(a) for a in node.attribute if a.name == "mode"),
                    b"constant")
        if (node.op_type != "Pad" or mode not in (b"constant", "constant") or len(users) != 1
                or users[0].op_type != "QuantizeLinear"
                or list(users[0].input[1:3]) != list(source.input[1:3])
                or (len(node.input) > 2 and node.input[2])):
            continue
        quantize = users[0]
        node.input[0] = source.input[0]
        inputs = list(node.input[:2]) + [source.input[2]]
        del node.input[:]
        node.input.extend(inputs)
        node.output[0] = quantize.output[0]
        dropped.add(quantize.name)
        counts["Pad"] += 1
    kept = [node for node in model.graph.node if node.name not in dropped]
    read = {name for node in kept for name in node.input}
    read.update(item.name for item in model.graph.output)
    kept = [node for node in kept if node.op_type not in ("DequantizeLinear", "Constant")
            or node.output[0] in read]
    del model.graph.node[:]
    model.graph.node.extend(kept)
    return counts


def _scalar(model: onnx.ModelProto, name: str, producers) -> Optional[np.ndarray]:
    """The value of a one-element initializer or Constant output, None for anything else."""
    found = next((numpy_helper.to_array(t) for t in model.graph.initializer if t.name == name),
                 None)
    node = producers.get(name)
    if found is None and node is not None and node.op_type == "Constant":
        value = next((a.t for a in node.attribute if a.name == "value"), None)
        found = numpy_helper.to_array(value) if value is not None else None
    return found if found is not None and found.size == 1 else None


def _fold_scaling(model: onnx.ModelProto, node: onnx.NodeProto, source: onnx.NodeProto,
                  users, producers, consumers) -> bool:
    """``DequantizeLinear (source) -> node (Div or Mul by a positive number) ->
    QuantizeLinear`` whose readers are all DequantizeLinear: rewire the readers to the source's
    quantised tensor, its zero point and its scale divided (multiplied) by the number
    (``integer_data_movement``). Returns whether it did."""
    factor = _scalar(model, node.input[1], producers)
    scale = _scalar(model, source.input[1], producers)
    if (factor is None or scale is None or len(source.input) < 3 or not source.input[2]
            or not float(factor) > 0 or len(users) != 1 or users[0].op_type != "QuantizeLinear"):
        return False
    readers = consumers.get(users[0].output[0], [])
    if not readers or any(reader.op_type != "DequantizeLinear" for reader in readers):
        return False
    value = float(scale) / float(factor) if node.op_type == "Div" else float(scale) * float(factor)
    name = f"{node.output[0]}_folded_scale"
    model.graph.initializer.append(numpy_helper.from_array(np.array(value, np.float32), name))
    for reader in readers:
        reader.input[0], reader.input[1], reader.input[2] = (source.input[0], name,
                                                             source.input[2])
    return True


def _method(method: str):
    """(onnxruntime CalibrationMethod, its extra_options) of a ``CALIBRATION_METHODS`` key or
    ``percentile:P`` (the P-th percentile of each activation's histogram)."""
    name, _, value = method.partition(":")
    if name not in CALIBRATION_METHODS or (value and name != "percentile"):
        raise ValueError(f"calibration method must be one of {sorted(CALIBRATION_METHODS)} or "
                         f"percentile:P, got {method!r}")
    if not value:
        return CALIBRATION_METHODS[name], {}
    try:
        percentile = float(value)
    except ValueError:
        percentile = -1.0
    if not 50.0 < percentile <= 100.0:
        raise ValueError(f"{method!r}: the percentile must be a number in (50, 100]")
    return CALIBRATION_METHODS[name], {"percentile": percentile}


def calibrate(float_model, method: str = DEFAULT_CALIBRATION,
              calibration_pairs: int = DEFAULT_CALIBRATION_PAIRS, op_types=QUANTIZED_OPS,
              reader: Optional[CalibrationReader] = None, **phone_options) -> TensorsData:
    """The activation ranges of ``float_model`` (a deploy export) over the pairs of ``reader``
    (default: ``calibration_pairs`` PhoneStereo("train") pairs), by ``method`` (a key of
    ``CALIBRATION_METHODS``, or ``percentile:P``): what ``quantize_static`` computes before it
    quantises, kept so that one calibration serves many quantisations (the calibration study
    and the sensitivity sweep)."""
    calibration_method, options = _method(method)
    float_model = Path(float_model)
    _check_deploy(float_model, onnx.load(str(float_model), load_external_data=False))
    if reader is None:
        reader = PhoneCalibrationReader(calibration_pairs, **phone_options)
    reader.rewind()
    with tempfile.TemporaryDirectory(prefix="zole_calibrate_") as folder:
        calibrator = create_calibrator(float_model, list(op_types),
                                       augmented_model_path=str(Path(folder) / "augmented.onnx"),
                                       calibrate_method=calibration_method,
                                       providers=["CPUExecutionProvider"],
                                       extra_options=options)
        # The histogram calibrators print their progress to stdout; the command line's
        # output is the exported file's name only.
        with contextlib.redirect_stdout(io.StringIO()):
            calibrator.collect_data(reader)
            ranges = calibrator.compute_data()
        del calibrator
    return ranges


def quantize_with_ranges(float_model, output, ranges: TensorsData,
                         float_layers: Iterable[str] = DEFAULT_FLOAT_LAYERS,
                         op_types=QUANTIZED_OPS,
                         recipe: Optional[Mapping[str, object]] = None,
                         align_channels: bool = True) -> Path:
    """Write the int8 QDQ model of the deploy model ``float_model`` to ``output`` (atomically)
    from the activation ``ranges`` of ``calibrate``: weights int8 symmetric per output channel,
    activations uint8 asymmetric, ``op_types`` quantised except ``float_nodes(float_layers)``.
    ``align_channels``: first ``align_symmetric_int8_convs`` (the ranges of the tensors it adds
    are their inputs'; the same results, faster kernels). metadata_props are kept, and
    ``zole.quantization`` holds ``recipe`` (JSON)."""
    float_model, output = Path(float_model), Path(output)
    source = onnx.load(str(float_model))
    _check_deploy(float_model, source)
    float_layers = list(float_layers)
    _check_float_layers(source, float_layers)
    kept_float = float_nodes(source, float_layers)
    if align_channels:
        new_tensors = align_symmetric_int8_convs(source, kept_float)
        ranges = TensorsData(ranges.calibration_method, {
            **ranges.data, **{name: ranges.data[origin] for name, origin in new_tensors.items()
                              if origin in ranges.data}})
    with tempfile.TemporaryDirectory(prefix="zole_quantize_") as folder:
        prepared = Path(folder) / "prepared.onnx"
        onnx.save(source, str(prepared))
        # What quantize_static does once it has the ranges (per_channel, no reduce_range).
        quantizer = QDQQuantizer(load_model_with_shape_infer(prepared), True, False,
                                 QuantType.QInt8, QuantType.QUInt8, ranges, [], kept_float,
                                 list(op_types), {})
        quantizer.quantize_model()
    quantizer.model.topological_sort()  # as quantize_static's save_model_to_file does
    quantized = quantizer.model.model
    integer_data_movement(quantized)
    kept = [prop for prop in source.metadata_props if prop.key != META_QUANTIZATION]
    del quantized.metadata_props[:]
    quantized.metadata_props.extend(kept)
    recipe = {"method": "onnxruntime.quantization QDQQuantizer", "format": "QDQ",
              "weights": "int8 symmetric, per output channel", "activations": "uint8 asymmetric",
              "quantized_ops": list(op_types),
              "channels_aligned": bool(align_channels),
              "float_nodes": ", ".join(["deploy/*", "predict_flow1"] + float_layers),
              **dict(recipe or {})}
    quantized.metadata_props.add(key=META_QUANTIZATION, value=json.dumps(recipe, sort_keys=True))
    onnx.checker.check_model(quantized)
    with atomic_write(output) as temporary:
        onnx.save(quantized, str(temporary))
    return output


def quantize_int8(float_model, output, calibration_pairs: int = DEFAULT_CALIBRATION_PAIRS,
                  op_types=QUANTIZED_OPS, method: str = DEFAULT_CALIBRATION,
                  float_layers: Iterable[str] = DEFAULT_FLOAT_LAYERS, calibration_dir=None,
                  **phone_options) -> Path:
    """``calibrate`` then ``quantize_with_ranges``: the int8 QDQ model of the float deploy
    model ``float_model`` (the recipe of the module docstring), calibrated on
    ``calibration_reader(calibration_pairs, calibration_dir)``: a folder of the user's own
    pairs, or PhoneStereo("train")."""
    float_layers = list(float_layers)
    _check_float_layers(onnx.load(str(float_model), load_external_data=False), float_layers)
    reader = calibration_reader(calibration_pairs, calibration_dir, **phone_options)
    ranges = calibrate(float_model, method, op_types=op_types, reader=reader)
    return quantize_with_ranges(float_model, output, ranges, float_layers, op_types, recipe={
        "calibration": f"{method} on {_calibration_label(reader, calibration_dir)}",
        CALIBRATION_SIZE: list(reader.largest)})


def int8_accuracy(models: Mapping[str, object], kind: str = "phone", split: str = "test",
                  root: Optional[str] = None, num_pairs: Optional[int] = None,
                  size=(320, 320), threads: int = 1) -> Dict[str, Dict[str, float]]:
    """``{name: zole.evaluation.evaluate(...)}`` (pooled EPE, 3px, ...; PSNR/SSIM) of each
    deploy model in ``models`` ({name: path}) on ``zole.data.factory.evaluation_data(kind,
    split, root, num_pairs, size)``, run as ``tools/evaluate.py --model`` runs it."""
    dataset, ground_truth = evaluation_data(kind, split, root, num_pairs, tuple(size))
    return _evaluate_models(models, dataset, ground_truth, threads)


def _evaluate_models(models: Mapping[str, object], dataset, ground_truth, threads: int = 1,
                     on_pair_error: Optional[Callable] = None) -> Dict[str, Dict[str, float]]:
    """``evaluate`` of each model; ``on_pair_error(name, index, epe_sum, count)`` if given."""
    # Imported here: zole.evaluation imports the PyTorch side, which the quantiser does not need.
    from zole.baselines import pairwise_predictor
    from zole.evaluation import evaluate

    results = {}
    for name, path in models.items():
        session = StereoSession(path, threads=threads)
        hook = None if on_pair_error is None else functools.partial(on_pair_error, name)
        results[name] = evaluate(pairwise_predictor(session.predictor()), dataset, ground_truth,
                                 batch_size=1, on_pair_error=hook)
    return results


def pair_errors(models: Mapping[str, object], kind: str = "phone", split: str = "val",
                root: Optional[str] = None, num_pairs: Optional[int] = None,
                size=(320, 320), threads: int = 1) -> Dict[str, np.ndarray]:
    """``{name: P x 2 float64}``: for each pair of ``evaluation_data(kind, split, root,
    num_pairs, size)``, the summed end-point error over its valid pixels and their count, of
    each deploy model in ``models`` ({name: path}); a model's pooled EPE (``int8_accuracy``) is
    ``pooled_epe`` of its rows. What ``calibration_margin`` resamples."""
    dataset, ground_truth = evaluation_data(kind, split, root, num_pairs, tuple(size))
    dataset = InMemoryCache(dataset)  # the pairs made once for every model
    found = {name: np.zeros((len(dataset), 2)) for name in models}

    def record(name, index, epe_sum, count):
        found[name][index] = (epe_sum, count)

    results = _evaluate_models(models, dataset, ground_truth, threads, record)
    if any("epe" not in result for result in results.values()):
        raise ValueError(f"{kind} {split} has no ground truth: per-pair errors need it")
    return found


def pooled_epe(errors: np.ndarray, draws: Optional[np.ndarray] = None):
    """The pooled EPE of P x 2 ``pair_errors`` rows, or of each resampling (rows of pair
    indices) as an array."""
    if draws is None:
        return float(errors[:, 0].sum() / errors[:, 1].sum())
    return errors[draws, 0].sum(axis=1) / errors[draws, 1].sum(axis=1)


def calibration_margin(float_errors: np.ndarray, errors: np.ndarray, default_errors: np.ndarray,
                       draws: int = 10_000, confidence: float = CALIBRATION_CONFIDENCE,
                       seed: int = 0) -> Tuple[float, float, float]:
    """How much closer to float32 one int8 model is than the default's: ``|EPE - EPE_float| -
    |EPE_default - EPE_float|`` (negative: closer) on the pairs of ``pair_errors``, and the
    two-sided ``confidence`` interval of a paired bootstrap over the pairs (the same resampled
    pairs for the three models). Returns (observed, low, high)."""
    count = len(float_errors)
    if not count == len(errors) == len(default_errors):
        raise ValueError("the three models' errors must cover the same pairs")

    def margin(draw=None):
        reference = pooled_epe(float_errors, draw)
        return (np.abs(pooled_epe(errors, draw) - reference)
                - np.abs(pooled_epe(default_errors, draw) - reference))

    rng = np.random.default_rng(seed)
    resampled = margin(rng.integers(0, count, size=(draws, count)))
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(resampled, [tail, 100 - tail])
    return float(margin()), float(low), float(high)


def choose_calibration(float_errors: np.ndarray, errors: Mapping[str, np.ndarray],
                       default: str = DEFAULT_CALIBRATION, **bootstrap
                       ) -> Tuple[str, Dict[str, Tuple[float, float, float]]]:
    """The recipe's rule for ``DEFAULT_CALIBRATION``, from ``pair_errors`` of float32
    (``float_errors``) and of the int8 model of each method (``errors``, ``default`` among
    them) on the same validation pairs: the method whose EPE is closest to float32 replaces
    ``default`` only if its ``calibration_margin`` interval lies below zero, a margin the pairs
    resolve; otherwise ``default`` stays. Returns (the method, {method: its margin})."""
    if default not in errors:
        raise ValueError(f"the default calibration {default!r} is not among {sorted(errors)}")
    margins = {method: calibration_margin(float_errors, values, errors[default], **bootstrap)
               for method, values in errors.items()}
    closest = min(margins, key=lambda method: margins[method][0])
    return (closest if margins[closest][2] < 0 else default), margins


def sensitivity_sweep(float_model, ranges: TensorsData, folder, layers: Optional[Sequence[str]]
                      = None, kind: str = "phone", split: str = "val",
                      num_pairs: Optional[int] = None, size=(320, 320),
                      op_types=QUANTIZED_OPS) -> Dict[str, float]:
    """Per-layer sensitivity: the EPE (``int8_accuracy``) of the int8 model with every layer
    quantised (key ``""``) and, for each of ``layers`` (default ``quantizable_layers``), with
    that one layer kept float32. The EPE a layer wins back when kept float is what its
    quantisation costs. Models are written to ``folder``."""
    float_model, folder = Path(float_model), Path(folder)
    if layers is None:
        layers = quantizable_layers(onnx.load(str(float_model), load_external_data=False))
    # the pairs and their ground truth made once for every model of the sweep
    dataset, ground_truth = evaluation_data(kind, split, None, num_pairs, tuple(size))
    dataset = InMemoryCache(dataset)
    if ground_truth is not None:
        ground_truth = [ground_truth[index] for index in range(len(dataset))]
    found = {}
    for layer in [""] + list(layers):
        path = quantize_with_ranges(float_model, folder / f"sweep_{layer or 'all'}.onnx",
                                    ranges, [layer] if layer else [], op_types)
        found[layer] = _evaluate_models({layer: path}, dataset, ground_truth)[layer]["epe"]
        path.unlink()
    return found
