"""Caffe HDF5 checkpoints (*.caffemodel.h5): layout, round trip and refusal of foreign files."""
import h5py
import numpy as np
import pytest

from zole.caffe.errors import CaffeFormatError
from zole.caffe.hdf5 import read_caffe_hdf5, write_caffe_hdf5
from zole.caffe.net import CaffeBlob, CaffeLayer, CaffeNet


def _net():
    rng = np.random.default_rng(5)
    return CaffeNet(layers=[
        CaffeLayer("conv1", "Convolution", [CaffeBlob(rng.standard_normal((8, 3, 7, 7))),
                                            CaffeBlob(rng.standard_normal(8))]),
        CaffeLayer("ReLU1", "ReLU"),
        CaffeLayer("img0s_aug", "DataAugmentation", [
            CaffeBlob(np.ones((1, 1, 1, 1))), CaffeBlob(np.zeros((1, 3, 4, 8))),
            CaffeBlob(np.full((1, 3, 1, 1), 0.4))]),
    ])


def test_layout_is_caffes(tmp_path):
    path = tmp_path / "net.caffemodel.h5"
    net = _net()
    write_caffe_hdf5(path, net)
    with h5py.File(path, "r") as h5file:
        assert list(h5file.keys()) == ["data"]
        assert sorted(h5file["data"].keys()) == ["ReLU1", "conv1", "img0s_aug"]
        assert sorted(h5file["data/conv1"].keys()) == ["0", "1"]
        assert len(h5file["data/ReLU1"]) == 0
        weight = h5file["data/conv1/0"]
        assert weight.dtype == np.float32 and weight.shape == (8, 3, 7, 7)
        assert np.array_equal(weight[()], net.layers[0].blobs[0].data.astype(np.float32))
        assert h5file["data/img0s_aug/2"].shape == (1, 3, 1, 1)


def test_round_trip_is_exact_in_float32(tmp_path):
    path = tmp_path / "net.caffemodel.h5"
    net = _net()
    write_caffe_hdf5(path, net)
    decoded = {layer.name: layer for layer in read_caffe_hdf5(path).layers}
    for layer in net.layers:
        assert decoded[layer.name].type == ""  # HDF5 keeps no layer types
        assert len(decoded[layer.name].blobs) == len(layer.blobs)
        for got, want in zip(decoded[layer.name].blobs, layer.blobs):
            assert got.data.dtype == np.float32
            assert np.array_equal(got.data, want.data.astype(np.float32))


def test_blob_order_follows_numbers_not_names(tmp_path):
    path = tmp_path / "many.h5"
    blobs = [CaffeBlob(np.full(index + 1, float(index))) for index in range(12)]
    write_caffe_hdf5(path, CaffeNet(layers=[CaffeLayer("x", "", blobs)]))
    (layer,) = read_caffe_hdf5(path).layers
    assert [blob.shape for blob in layer.blobs] == [(index + 1,) for index in range(12)]


@pytest.mark.parametrize("build, message", [
    (lambda f: f.create_group("weights"), "no 'data' group"),
    (lambda f: f.create_group("data"), "no layers"),
    (lambda f: f.create_dataset("data/conv1", data=[1.0]), "not a layer group"),
    (lambda f: f.create_dataset("data/conv1/1", data=[1.0]), "without gaps"),
    (lambda f: f.create_dataset("data/conv1/0", data=[1, 2]), "float datasets"),
], ids=["no-data", "empty", "dataset-layer", "gap", "int"])
def test_malformed_layouts_fail(tmp_path, build, message):
    path = tmp_path / "bad.caffemodel.h5"
    with h5py.File(path, "w") as h5file:
        build(h5file)
    with pytest.raises(CaffeFormatError, match=message):
        read_caffe_hdf5(path)


@pytest.mark.parametrize("data", [b"", b"\x89PNG\r\n\x1a\n" + b"\x00" * 64, b'{"a": 1}'],
                         ids=["empty", "png", "json"])
def test_foreign_files_fail_naming_the_file(tmp_path, data):
    path = tmp_path / "foreign.caffemodel.h5"
    path.write_bytes(data)
    with pytest.raises(CaffeFormatError, match="not a readable HDF5 file") as info:
        read_caffe_hdf5(path)
    assert str(path) in str(info.value)


def test_truncated_file_fails(tmp_path):
    path = tmp_path / "net.caffemodel.h5"
    write_caffe_hdf5(path, _net())
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    with pytest.raises(CaffeFormatError, match=str(path)):
        read_caffe_hdf5(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such Caffe HDF5 file"):
        read_caffe_hdf5(tmp_path / "absent.h5")


def test_layer_name_that_is_not_a_group_name_is_refused(tmp_path):
    with pytest.raises(ValueError, match="cannot name an HDF5 group"):
        write_caffe_hdf5(tmp_path / "x.h5", CaffeNet(layers=[CaffeLayer("a/b", "")]))
