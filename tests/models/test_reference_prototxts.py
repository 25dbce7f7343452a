"""prototxt_ref/ against the model's layer table, the instantiated modules and zole.config.

Every Caffe layer of the reference nets is compared with ``LAYER_TABLE`` (name, type, kernel,
stride, pad, num_output, bottoms through Concat layers, tops, ReLUs, param blocks, fillers);
test_dispnet.py checks the table's modules against the release's layer parameters written out
by hand. The training values (loss
weights, zoom, graph parameters, solver) are compared with the config dataclasses.
"""
import dataclasses
from pathlib import Path

import pytest
import torch

from zole.config import DISPNET_LOSS_WEIGHTS, PretrainConfig, ZoleConfig
from zole.inference import adapted_size
from zole.models import DispNetC, DispNetS, param_groups
from zole.models.dispnet import INPUT_SCALE, LEAKY_SLOPE, CorrelationSpec
from zole.prototxt import load, repeated

REFERENCE_DIR = Path(__file__).resolve().parents[2] / "prototxt_ref"
WEIGHTED = ("Convolution", "Deconvolution")


def net(name):
    return load(REFERENCE_DIR / name)


def layers_by_name(prototxt):
    layers = repeated(prototxt, "layer")
    names = [layer["name"] for layer in layers]
    assert len(names) == len(set(names)), "layer names must be unique"
    return dict(zip(names, layers))


def producers(prototxt):
    """blob -> the layer whose top it is (in-place layers such as ReLU are skipped)."""
    made = {}
    for layer in repeated(prototxt, "layer"):
        for top in repeated(layer, "top"):
            if top not in repeated(layer, "bottom"):
                made[top] = layer
    return made


def resolve(prototxt, blob):
    """The blobs a Concat (axis 1) joins into ``blob``, or (blob,)."""
    layer = producers(prototxt).get(blob)
    if layer is not None and layer["type"] == "Concat" and layer.get(
            "concat_param", {}).get("axis", 1) == 1:
        return tuple(repeated(layer, "bottom"))
    return (blob,)


@pytest.fixture(scope="module")
def skeletons():
    with torch.device("meta"):
        return {"DispNetC": DispNetC(1.0), "DispNetS": DispNetS(1.0)}


def check_network(prototxt, model, inputs, suffix="", shared_names=False, inherits_mults=False,
                  extra_weighted=()):
    """The layers ``<table name><suffix>`` of ``prototxt`` against ``model``'s table.

    ``inputs``: prototxt blob -> table blob for the network inputs (img0, img1)."""
    layers = layers_by_name(prototxt)
    weighted = [layer["name"] for layer in repeated(prototxt, "layer")
                if layer["type"] in WEIGHTED and layer["name"].endswith(suffix)
                and layer["name"] not in extra_weighted]
    assert weighted == [name + suffix for name, _, _ in model.caffe_layers()]

    def table_blob(blob):
        if blob in inputs:
            return inputs[blob]
        assert blob.endswith(suffix), blob
        return blob[:len(blob) - len(suffix)] if suffix else blob

    relu_blobs = set()
    for layer in repeated(prototxt, "layer"):
        if layer["type"] == "ReLU":
            assert repeated(layer, "bottom") == repeated(layer, "top")  # in place
            assert layer["relu_param"]["negative_slope"] == LEAKY_SLOPE
            relu_blobs.add(layer["top"])
    relu_tops = set()

    for entry in model.LAYER_TABLE:
        layer = layers[entry.name + suffix]
        assert layer["type"] == entry.type, entry.name
        if isinstance(entry, CorrelationSpec):
            assert layer["correlation_param"] == {
                "pad": entry.pad, "kernel_size": entry.kernel_size,
                "max_displacement": entry.max_displacement, "stride_1": entry.stride_1,
                "stride_2": entry.stride_2}
            assert tuple(table_blob(b) for b in repeated(layer, "bottom")) == entry.bottoms
            assert table_blob(layer["top"]) == entry.top
            continue
        conv = layer["convolution_param"]
        assert (conv["num_output"], conv["kernel_size"], conv["stride"], conv["pad"]) == (
            entry.num_output, entry.kernel_size, entry.stride, entry.pad), entry.name
        assert conv["weight_filler"] == {"type": "msra"}
        assert conv["bias_filler"] == {"type": "constant"}
        bottoms = tuple(tuple(table_blob(b) for b in resolve(prototxt, bottom))
                        for bottom in repeated(layer, "bottom"))
        assert bottoms == entry.bottoms, entry.name
        assert tuple(table_blob(t) for t in repeated(layer, "top")) == entry.tops, entry.name
        params = repeated(layer, "param")
        assert len(params) == 2, entry.name
        for param, suffix_name, mults in zip(params, ("w", "b"),
                                             (entry.weight_mult, entry.bias_mult)):
            if shared_names:
                assert param["name"] == f"{entry.name}_{suffix_name}"
            if inherits_mults:
                assert "lr_mult" not in param and "decay_mult" not in param
            else:
                assert (param["lr_mult"], param["decay_mult"]) == mults, entry.name
        for top, blob in zip(entry.tops, repeated(layer, "top")):
            assert (blob in relu_blobs) == entry.leaky_relu, blob
            if blob in relu_blobs:
                relu_tops.add(top)
    return relu_tops


# -- the networks -----------------------------------------------------------------------------
def test_dispnetc_deploy_layers(skeletons):
    prototxt = net("DispNetC_deploy.prototxt")
    relus = check_network(prototxt, skeletons["DispNetC"],
                          {"img0_nomean_resize": "img0", "img1_nomean_resize": "img1"})
    assert len(relus) == 18
    assert sorted(relus) == sorted(["conv1a", "conv1b", "conv2a", "conv2b", "conv_redir",
                                    "conv3", "conv3_1", "conv4", "conv4_1", "conv5", "conv5_1",
                                    "conv6", "conv6_1", "deconv5", "deconv4", "deconv3",
                                    "deconv2", "deconv1"])


def test_dispnets_deploy_layers(skeletons):
    prototxt = net("DispNetS_deploy.prototxt")
    relus = check_network(prototxt, skeletons["DispNetS"],
                          {"img0_nomean_resize": "img0", "img1_nomean_resize": "img1"})
    assert len(relus) == 15
    assert "corr" not in layers_by_name(prototxt) and "conv_redir" not in layers_by_name(prototxt)


def test_dispnetc_train_layers(skeletons):
    relus = check_network(net("DispNetC_train.prototxt"), skeletons["DispNetC"],
                          {"img0_aug": "img0", "img1_aug": "img1"})
    assert len(relus) == 18


def test_correlation_params_equal_the_model_module(skeletons):
    corr = layers_by_name(net("DispNetC_deploy.prototxt"))["corr"]["correlation_param"]
    module = skeletons["DispNetC"].corr
    assert corr == {"pad": module.pad, "kernel_size": module.kernel_size,
                    "max_displacement": module.max_displacement, "stride_1": module.stride_1,
                    "stride_2": module.stride_2}
    assert corr == {"pad": 40, "kernel_size": 1, "max_displacement": 40, "stride_1": 1,
                    "stride_2": 1}


@pytest.mark.parametrize("file", ["DispNetC_deploy.prototxt", "DispNetS_deploy.prototxt"])
def test_deploy_pipeline_matches_zole_inference(file):
    prototxt = net(file)
    layers = layers_by_name(prototxt)
    made = producers(prototxt)
    dims = layers["img0"]["input_param"]["shape"]["dim"]
    assert layers["img1"]["input_param"]["shape"]["dim"] == dims
    _, channels, height, width = dims
    adapted_h, adapted_w = adapted_size(height, width)
    assert channels == 3 and (adapted_h, adapted_w) != (height, width)
    for view in ("img0", "img1"):
        scale = made[f"{view}s"]
        assert scale["type"] == "Eltwise" and scale["bottom"] == view
        assert scale["eltwise_param"]["coeff"] == pytest.approx(INPUT_SCALE, rel=1e-15)
        aug = layers[f"{view}s_aug"]
        assert aug["type"] == "DataAugmentation" and aug["bottom"] == f"{view}s"
        params = aug["augmentation_param"]
        assert params["mean_per_pixel"] is False
        assert (params["crop_width"], params["crop_height"]) == (width, height)
        resize = made[f"{view}_nomean_resize"]
        assert resize["type"] == "Resample" and resize["bottom"] == aug["top"]
        assert (resize["resample_param"]["height"], resize["resample_param"]["width"]) == (
            adapted_h, adapted_w)
    disparity = made["disparity"]
    assert disparity["type"] == "Power" and disparity["power_param"]["scale"] == -1
    scaled = made[disparity["bottom"]]
    assert scaled["type"] == "Eltwise"
    assert scaled["eltwise_param"]["coeff"] == pytest.approx(width / adapted_w, rel=1e-15)
    back = made[scaled["bottom"]]
    assert back["type"] == "Resample" and back["bottom"] == "predict_flow1"
    assert (back["resample_param"]["height"], back["resample_param"]["width"]) == (height, width)
    assert all(layer["resample_param"]["type"] == "LINEAR"
               for layer in repeated(prototxt, "layer") if layer["type"] == "Resample")


def test_dispnetc_train_losses_and_data():
    prototxt = net("DispNetC_train.prototxt")
    layers = layers_by_name(prototxt)
    made = producers(prototxt)
    config = PretrainConfig()
    losses = [layer for layer in repeated(prototxt, "layer") if layer["type"] == "L1Loss"]
    assert [layer["name"] for layer in losses] == [f"flow_loss{n}" for n in range(6, 0, -1)]
    assert tuple(layer["loss_weight"] for layer in losses) == DISPNET_LOSS_WEIGHTS
    assert config.loss_weights == DISPNET_LOSS_WEIGHTS
    for level, loss in zip(range(6, 0, -1), losses):
        assert loss["l1_loss_param"] == {"l2_per_location": False,
                                         "normalize_by_num_entries": True}
        prediction, ground_truth = (made[blob] for blob in repeated(loss, "bottom"))
        assert prediction["type"] == "NegReLU"
        assert prediction["bottom"] == f"predict_flow{level}"
        assert prediction["relu_param"]["negative_slope"] == 0
        assert ground_truth["type"] == "Downsample"
        assert repeated(ground_truth, "bottom") == ["disp_gt_neg", f"predict_flow{level}"]
        assert repeated(ground_truth, "propagate_down") == [False, False]
    negate = made["disp_gt_neg"]
    assert negate["type"] == "Power" and negate["power_param"]["scale"] == -1
    assert layers["data"]["data_param"]["batch_size"] == config.batch_size
    crop_h, crop_w = config.crop
    for name in ("img0s_aug", "img1s_aug"):
        params = layers[name]["augmentation_param"]
        assert (params["crop_height"], params["crop_width"]) == (crop_h, crop_w)


def solver_matches(solver, adam):
    assert solver["type"] == "Adam"
    assert solver["base_lr"] == adam.lr
    assert solver["momentum"] == adam.beta1 and solver["momentum2"] == adam.beta2
    assert solver["delta"] == adam.eps and solver["weight_decay"] == adam.weight_decay


def test_dispnetc_solver_matches_pretrain_config():
    solver = net("DispNetC_solver.prototxt")
    config = PretrainConfig()
    solver_matches(solver, config.solver)
    assert solver["net"] == "DispNetC_train.prototxt"
    assert solver["lr_policy"] == "multistep" and solver["gamma"] == config.lr_gamma
    assert tuple(repeated(solver, "stepvalue")) == config.lr_steps
    assert solver["max_iter"] == config.iterations


# -- ZOLE ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def zole_net():
    return net("ZOLE_train.prototxt")


def test_zole_main_and_zoom_copies_are_dispnetc(zole_net, skeletons):
    model = skeletons["DispNetC"]
    check_network(zole_net, model, {"img0_nomean": "img0", "img1_nomean": "img1"},
                  shared_names=True, extra_weighted=("predict_disp_up",) + tuple(
                      name + "_zoom" for name, _, _ in model.caffe_layers()))
    relus = check_network(zole_net, model, {"img0_zoom": "img0", "img1_zoom": "img1"},
                          suffix="_zoom", shared_names=True, inherits_mults=True)
    assert len(relus) == 18


def test_zole_zoom_branch_is_eq1_with_the_config_ratio(zole_net):
    config = ZoleConfig()
    layers = layers_by_name(zole_net)
    made = producers(zole_net)
    crop_h, crop_w = config.crop
    zoomed = (round(config.zoom * crop_h), round(config.zoom * crop_w))
    for view in ("img0", "img1"):
        up = layers[f"zoom_up_{view}"]
        assert up["type"] == "Resample" and up["bottom"] == f"{view}_nomean_dom"
        size = (up["resample_param"]["height"], up["resample_param"]["width"])
        assert size == zoomed
        assert size[1] / crop_w == pytest.approx(config.zoom)
        assert size[0] % 64 == 0 and size[1] % 64 == 0  # no extra adapted-size resize needed
    fine = made["disp_fine"]
    assert fine["type"] == "Power"
    assert fine["power_param"]["scale"] == pytest.approx(1.0 / config.zoom, rel=1e-15)
    down = made[fine["bottom"]]
    assert down["type"] == "Resample"
    assert (down["resample_param"]["height"], down["resample_param"]["width"]) == config.crop
    back = made[down["bottom"]]
    assert back["type"] == "Resample" and back["bottom"] == "predict_flow1_zoom"
    assert (back["resample_param"]["height"], back["resample_param"]["width"]) == zoomed


def test_zole_losses_match_the_config(zole_net):
    config = ZoleConfig()
    layers = layers_by_name(zole_net)
    made = producers(zole_net)
    synthetic, target = layers["loss_synthetic"], layers["loss_target"]
    assert synthetic["type"] == target["type"] == "WeightedL1Loss"
    assert synthetic["weighted_l1_loss_param"]["weight"] == config.synthetic_weight
    assert target["weighted_l1_loss_param"]["weight"] == config.target_weight
    for loss in (synthetic, target):
        assert repeated(loss, "propagate_down") == [True, False]
        assert made[repeated(loss, "bottom")[0]]["type"] == "NegReLU"
    assert repeated(synthetic, "bottom")[1] == "disp_syn_neg"
    assert repeated(target, "bottom")[1] == "disp_fine"
    graph = layers["loss_graph"]
    assert graph["type"] == "GraphLaplacianLayer"
    assert graph["loss_weight"] == config.graph_weight
    assert graph["graph_laplacian_param"] == dataclasses.asdict(config.graph)
    assert repeated(graph, "bottom") == ["predict_disp_dom", "img0_dom", "predict_disp_dom",
                                         "disp_fine"]
    assert repeated(graph, "propagate_down") == [True, False, False, False]
    # s is the full-resolution prediction of the target pairs: predict_flow1 upsampled x2.
    split = made["predict_disp_dom"]
    assert split["type"] == "Slice" and split["bottom"] == "predict_disp"
    upsample = made["predict_disp"]
    assert upsample["bottom"] == "predict_flow1"
    assert upsample["convolution_param"]["weight_filler"] == {"type": "bilinear"}
    assert repeated(upsample, "param") == [{"lr_mult": 0, "decay_mult": 0}]


def test_zole_data_batch_and_crop_match_the_config(zole_net):
    config = ZoleConfig()
    layers = layers_by_name(zole_net)
    data = [layer for layer in repeated(zole_net, "layer") if layer["type"] == "CustomData"]
    assert [layer["name"] for layer in data] == ["data_synthetic", "data_target"]
    assert sum(layer["data_param"]["batch_size"] for layer in data) == config.batch_size
    half = layers["data_synthetic"]["data_param"]["batch_size"]
    for name in ("predict_disp_split", "img0_nomean_split", "img1_nomean_split"):
        assert layers[name]["slice_param"] == {"axis": 0, "slice_point": half}
    for name in ("img0s_aug", "img1s_aug"):
        params = layers[name]["augmentation_param"]
        assert (params["crop_height"], params["crop_width"]) == config.crop


def test_zole_solver_matches_zole_config():
    solver = net("ZOLE_solver.prototxt")
    config = ZoleConfig()
    solver_matches(solver, config.solver)
    assert solver["base_lr"] == 5e-5
    assert solver["net"] == "ZOLE_train.prototxt" and solver["lr_policy"] == "fixed"
    assert solver["max_iter"] == config.iterations
    assert solver["test_interval"] == config.val_every


# -- parameter groups against the train prototxt ------------------------------------------------
@pytest.mark.parametrize("file, cls", [("DispNetC_train.prototxt", DispNetC),
                                       ("DispNetS_deploy.prototxt", DispNetS)])
def test_param_groups_mirror_lr_and_decay_mult(file, cls):
    weight_decay = 4e-4
    model = cls(0.125)
    groups = param_groups(model, weight_decay)
    where = {}
    for group in groups:
        for name, parameter in zip(group["names"], group["params"]):
            assert id(parameter) not in where, name
            where[id(parameter)] = group
    layers = layers_by_name(net(file))
    frozen = 0
    for name, _, module in model.caffe_layers():
        for param, parameter in zip(repeated(layers[name], "param"), (module.weight, module.bias)):
            if param["lr_mult"] == 0:
                assert id(parameter) not in where and not parameter.requires_grad, name
                frozen += 1
                continue
            group = where[id(parameter)]
            assert group["lr_mult"] == param["lr_mult"]
            assert group["weight_decay"] == pytest.approx(weight_decay * param["decay_mult"])
    assert frozen == 10  # deconv5 .. deconv1, upsample_flow6to5 .. upsample_flow2to1 biases
    trainable = {id(p) for p in model.parameters() if p.requires_grad}
    assert trainable == set(where)
    optimizer = torch.optim.Adam(groups, lr=1e-4)
    assert [g["weight_decay"] for g in optimizer.param_groups] == [weight_decay, 0.0]


def test_param_groups_refuse_a_thawed_deconvolution_bias():
    model = DispNetC(0.125)
    model.deconv3.bias.requires_grad_(True)
    with pytest.raises(ValueError, match="deconv3.bias has lr_mult 0"):
        param_groups(model, 4e-4)
    with pytest.raises(ValueError, match="weight_decay"):
        param_groups(DispNetC(0.125), -1.0)
