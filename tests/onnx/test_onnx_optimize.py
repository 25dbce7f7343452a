"""zole.onnx.optimize: the CPU rewrites change the graph, not the result, and keep the weights."""
import collections

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F

from zole.models import build_model
from zole.onnx.export import export_network
from zole.onnx.optimize import (NCHWC_BLOCK, SYMMETRIC_INPUT_ALIGNMENT, SYMMETRIC_OUTPUT_CHANNELS,
                                align_symmetric_int8_convs, space_to_depth_weight,
                                space_to_depth_weight_inverse, subpixel_weight,
                                subpixel_weight_inverse, unfold_weights)


def test_subpixel_weight_is_the_deconvolution():
    """Four 2 x 2 phase convolutions of the padded input, cropped and interleaved, are the
    4/2/1 deconvolution; checked in PyTorch, independently of the ONNX rewrite."""
    torch.manual_seed(0)
    x, weight = torch.randn(2, 5, 6, 7), torch.randn(5, 3, 4, 4)
    expected = F.conv_transpose2d(x, weight, stride=2, padding=1)
    phases = F.conv2d(x, torch.from_numpy(subpixel_weight(weight.numpy())), padding=1)
    h, w = x.shape[2:]
    crops = [phases[:, (2 * a + b) * 3:(2 * a + b + 1) * 3, a:a + h, b:b + w]
             for a in (0, 1) for b in (0, 1)]
    got = F.pixel_shuffle(torch.stack(crops, 2).reshape(2, 3 * 4, h, w), 2)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    assert np.array_equal(subpixel_weight_inverse(subpixel_weight(weight.numpy())),
                          weight.numpy())


def test_unfold_weights_restores_slices_and_phases():
    rng = np.random.default_rng(0)
    conv, deconv, bias = (rng.standard_normal(shape).astype(np.float32)
                          for shape in ((4, 7, 3, 3), (6, 2, 4, 4), (2,)))
    folded = {"c.weight/in_0_5": conv[:, :5], "c.weight/in_5_7": conv[:, 5:],
              "d.weight/subpixel": subpixel_weight(deconv), "d.bias/subpixel": np.tile(bias, 4),
              "unrelated/in_x_y": bias}
    restored = unfold_weights(folded)
    assert set(restored) == {"c.weight", "d.weight", "d.bias"}
    assert np.array_equal(restored["c.weight"], conv)
    assert np.array_equal(restored["d.weight"], deconv)
    assert np.array_equal(restored["d.bias"], bias)
    # zero channels appended for the int8 kernels, also on a slice: cropped first
    padded = np.zeros((16, 4, 3, 3), np.float32)
    padded[:4, :2] = conv[:, 5:]
    restored = unfold_weights({"c.weight/in_0_5": conv[:, :5], "c.weight/in_5_7/padded_4_2": padded,
                               "b/padded_2": np.concatenate([bias, np.zeros(14, np.float32)])})
    assert np.array_equal(restored["c.weight"], conv) and np.array_equal(restored["b"], bias)


def _run(model: onnx.ModelProto, feed):
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, feed)[0]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    # width 0.25: Convolution2 .. 8 read whole blocks + 1 flow channel (257 .. 49), so the
    # split applies to them; Convolution10 (16 + 8 + 1) stays
    network = build_model("DispNetC", width=0.25).eval()
    with torch.no_grad():
        for name, parameter in network.named_parameters():
            if name.endswith("bias"):
                parameter.normal_(0.0, 0.1)
    return network


def test_rewrites_keep_the_result_and_the_weight_names(model):
    plain = export_network(model, optimize=False)
    optimized = export_network(model)
    folded = export_network(model, fold_weights=True)
    ops = {name: collections.Counter(node.op_type for node in graph.graph.node)
           for name, graph in (("plain", plain), ("optimized", optimized), ("folded", folded))}
    assert ops["plain"]["ConvTranspose"] == 10 and ops["optimized"]["ConvTranspose"] == 0
    assert ops["optimized"]["DepthToSpace"] == 10
    # Convolutions on a Concat split where the leading inputs fill whole blocks of 16: each
    # iconv layer [skip, deconvN, flow] (Convolution10 at this width: [16], [8 + 1])
    wide = {name.split("/")[0]: int(name.rsplit("_", 1)[1]) for name in
            (tensor.name for tensor in folded.graph.initializer) if "/in_0_" in name}
    iconv = {name for name, _, _ in model.caffe_layers() if model.layer_spec(name).role == "iconv"}
    assert set(wide) == {name + ".weight" for name in iconv}
    assert all(channels % NCHWC_BLOCK == 0 for channels in wide.values())
    # a split whose wide part is one tensor (Convolution10's conv1a skip) reads it directly
    for graph in (optimized, folded):
        assert not any(node.op_type == "Concat" and len(node.input) == 1
                       for node in graph.graph.node)
    keys = set(model.state_dict()) - {"mean"}
    assert {tensor.name for tensor in optimized.graph.initializer} == keys
    folded_names = {tensor.name for tensor in folded.graph.initializer}
    assert any(name.endswith("/subpixel") for name in folded_names)
    # conv1 and conv2 run per view on their one weight (no batch Concat / Slice of the views)
    for layer in ("conv1", "conv2"):
        readers = [node for node in plain.graph.node if f"{layer}.weight" in node.input]
        assert len(readers) == 2 and len({node.input[0] for node in readers}) == 2
    assert not any(node.op_type == "Concat" and set(node.input) == {"img0", "img1"}
                   for node in plain.graph.node)
    # conv1 (7 x 7, stride 2, 3 channels) on a space-to-depth input in the quantiser's export
    # only, one per view, both on one stored weight
    assert ops["folded"]["SpaceToDepth"] == 2 and ops["optimized"]["SpaceToDepth"] == 0
    assert "conv1.weight/space_to_depth" in folded_names and "conv1.weight" not in folded_names
    assert sum(t.name == "conv1.weight/space_to_depth" for t in folded.graph.initializer) == 1
    arrays = {t.name: onnx.numpy_helper.to_array(t) for t in folded.graph.initializer}
    arrays.update(unfold_weights(arrays))
    for key in keys:
        assert np.array_equal(arrays[key], model.state_dict()[key].numpy()), key

    # conv3 (81 + 16 = 97 input channels) reads zero channels up to 7 whole blocks in the
    # float32 export, its weight padded in the graph (the stored conv3.weight unchanged)
    producers = {out: node for node in optimized.graph.node for out in node.output}
    conv3 = next(node for node in optimized.graph.node if node.name == "/conv3/Conv")
    assert [producers[name].op_type for name in conv3.input[:2]] == ["Pad", "Pad"]
    assert producers[conv3.input[1]].input[0] == "conv3.weight"
    pads = next(onnx.numpy_helper.to_array(node.attribute[0].t) for node in optimized.graph.node
                if node.output[0] == producers[conv3.input[0]].input[1])
    assert pads.tolist() == [0, 0, 0, 0, 0, 7 * NCHWC_BLOCK - 97, 0, 0]
    assert not any(node.op_type == "Pad" and "/blocks/" in node.name for node in folded.graph.node)
    torch.manual_seed(1)
    feed = {"img0": torch.randn(1, 3, 64, 192).numpy(), "img1": torch.randn(1, 3, 64, 192).numpy()}
    reference = _run(plain, feed)
    assert np.abs(reference).max() > 0.1
    for graph in (optimized, folded):
        np.testing.assert_allclose(_run(graph, feed), reference, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("kernel", [3, 5, 7])
def test_a_stride_two_convolution_is_a_stride_one_one_on_space_to_depth(kernel):
    rng = np.random.default_rng(kernel)
    weight = rng.standard_normal((5, 3, kernel, kernel)).astype(np.float32)
    blocked = space_to_depth_weight(weight)
    p = (kernel - 1) // 2
    assert blocked.shape == (5, 12, p + 1, p + 1)
    assert np.array_equal(space_to_depth_weight_inverse(blocked), weight)
    x = torch.from_numpy(rng.standard_normal((2, 3, 20, 28)).astype(np.float32))
    expected = torch.nn.functional.conv2d(x, torch.from_numpy(weight), stride=2, padding=p)
    # ONNX SpaceToDepth: channel (2 py + px) C + c holds x[c, 2 i + py, 2 j + px]
    stacked = x.reshape(2, 3, 10, 2, 14, 2).permute(0, 3, 5, 1, 2, 4).reshape(2, 12, 10, 14)
    padded = torch.nn.functional.pad(stacked, (-(-p // 2), p // 2, -(-p // 2), p // 2))
    got = torch.nn.functional.conv2d(padded, torch.from_numpy(blocked))
    assert got.shape == expected.shape
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_no_dead_nodes_and_conv2_reads_conv1s_stacked_output(model):
    for graph in (export_network(model), export_network(model, fold_weights=True)):
        consumed = {name for node in graph.graph.node for name in node.input}
        outputs = {output.name for output in graph.graph.output}
        dead = [node.name for node in graph.graph.node
                if not any(name in consumed or name in outputs for name in node.output)]
        assert not dead
        producers = {output: node for node in graph.graph.node for output in node.output}
        conv2 = next(node for node in graph.graph.node
                     if node.op_type == "Conv" and node.input[1].startswith("conv2.weight"))
        relu = producers[conv2.input[0]]
        assert relu.op_type == "LeakyRelu"  # not a Concat of conv1's two halves
        assert producers[relu.input[0]].input[1].startswith("conv1.weight")


def test_drop_dead_nodes_keeps_what_the_output_needs():
    from zole.onnx.optimize import drop_dead_nodes
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [2])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [2])
    nodes = [onnx.helper.make_node("Relu", ["x"], ["a"], name="used"),
             onnx.helper.make_node("Neg", ["x"], ["unused"], name="dead"),
             onnx.helper.make_node("Abs", ["unused"], ["unused2"], name="dead2"),
             onnx.helper.make_node("Neg", ["a"], ["y"], name="out")]
    graph = onnx.helper.make_model(onnx.helper.make_graph(nodes, "g", [x], [y]), ir_version=8,
                                   opset_imports=[onnx.helper.make_opsetid("", 17)])
    assert drop_dead_nodes(graph) == 2
    assert [node.name for node in graph.graph.node] == ["used", "out"]
    feed = {"x": np.array([-1.0, 2.0], np.float32)}
    np.testing.assert_array_equal(_run(graph, feed), [-0.0, -2.0])


def test_symmetric_int8_alignment_keeps_the_result_and_the_weights(model):
    """Zero channels where MLAS's symmetric int8 convolution needs them: the outputs stay the
    same, the float32 Convs named keep their weights, and the weights come back cropped."""
    folded = export_network(model, fold_weights=True)
    aligned = onnx.ModelProto()
    aligned.CopyFrom(folded)
    last = next(node.name for node in folded.graph.node if "predict_flow1" in node.output)
    kept = [last] + [node.name for node in folded.graph.node if node.name.startswith("/Convolution8/")]
    new_tensors = align_symmetric_int8_convs(aligned, kept)
    weights = {t.name: onnx.numpy_helper.to_array(t) for t in aligned.graph.initializer}
    producers = {out: node for node in aligned.graph.node for out in node.output}
    shapes = {node.name: weights[node.input[1]].shape for node in aligned.graph.node
              if node.op_type == "Conv"}
    for name, shape in shapes.items():
        if name in kept:
            assert "/padded_" not in next(n.input[1] for n in aligned.graph.node if n.name == name)
        elif "upsample_flow" not in name:  # 4 phases of 1 channel: left as they are
            assert shape[1] % SYMMETRIC_INPUT_ALIGNMENT == 0, (name, shape)
            assert shape[0] >= SYMMETRIC_OUTPUT_CHANNELS, (name, shape)
    # conv3 reads the correlation's 81 channels and conv_redir's 16 through a Pad to 100;
    # iconv1's two halves (8 outputs) and the predict_flow layers (1) get zero filters to 16
    assert shapes["/conv3/Conv"][1] == 100
    assert producers[next(n.input[0] for n in aligned.graph.node
                          if n.name == "/conv3/Conv")].op_type == "Pad"
    assert shapes["/Convolution10/Conv/blocked/wide_conv"][0] == 16
    assert shapes["/Convolution10/Conv/blocked/thin_conv"][:2] == (16, 12)
    assert shapes["/Convolution9/Conv"][0] == 16 and shapes["/Convolution1/Conv"][0] == 16
    # predict_flow1 stays float32 as it was and reads iconv1's 8 real channels
    assert shapes[last] == (1, 8, 3, 3) and producers[
        next(n.input[0] for n in aligned.graph.node if n.name == last)].op_type == "Slice"
    assert all(producers[name].op_type in ("Pad", "Slice") and producers[name].input[0] == origin
               for name, origin in new_tensors.items())
    arrays = dict(weights)
    arrays.update(unfold_weights(arrays))
    for key, value in model.state_dict().items():
        if key != "mean":
            assert np.array_equal(arrays[key], value.numpy()), key
    torch.manual_seed(2)
    feed = {"img0": torch.randn(1, 3, 64, 128).numpy(), "img1": torch.randn(1, 3, 64, 128).numpy()}
    reference = _run(folded, feed)
    assert np.abs(reference).max() > 0.1
    np.testing.assert_allclose(_run(aligned, feed), reference, rtol=1e-5, atol=1e-5)
