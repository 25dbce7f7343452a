"""zole.io: round trips of every format and clear errors that name the file."""
import numpy as np
import pytest

from zole.io import (colorize_disparity, read_disparity, read_image, read_kitti_disparity,
                          read_pair, read_pfm, write_disparity, write_disparity_png, write_image,
                          write_kitti_disparity, write_pfm)


def _array(shape, seed=0):
    return np.random.default_rng(seed).uniform(-50, 200, shape).astype(np.float32)


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (5, 7, 3), (1, 1)])
def test_pfm_round_trip(tmp_path, little_endian, shape):
    array = _array(shape)
    array.flat[0] = np.inf  # PFM keeps non-finite values (Middlebury's unknown = inf)
    path = tmp_path / "x.pfm"
    write_pfm(path, array, little_endian=little_endian)
    back = read_pfm(path)
    assert back.dtype == np.float32 and back.shape == shape
    np.testing.assert_array_equal(back, array)


def test_pfm_layout_is_bottom_up_with_endian_scale(tmp_path):
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    path = tmp_path / "x.pfm"
    write_pfm(path, array, little_endian=False)
    data = path.read_bytes()
    header = b"Pf\n3 2\n1.0\n"
    assert data.startswith(header)
    np.testing.assert_array_equal(np.frombuffer(data[len(header):], ">f4"), [3, 4, 5, 0, 1, 2])
    # a hand-written little-endian 3-channel file with W and H on separate lines
    pixels = np.arange(2 * 2 * 3, dtype="<f4")
    (tmp_path / "y.pfm").write_bytes(b"PF\n2\n2\n-1.0\n" + pixels.tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "y.pfm"),
                                  pixels.reshape(2, 2, 3)[::-1])


def test_kitti_png_round_trip(tmp_path):
    disp = np.abs(_array((6, 9))) % 200
    disp[0, 0] = np.nan
    disp[1, 1] = 0.001  # valid but below 1/512 px: must stay valid
    path = tmp_path / "d.png"
    write_kitti_disparity(path, disp)
    back = read_kitti_disparity(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(back), np.isnan(disp))
    np.testing.assert_allclose(back[1:, 2:], disp[1:, 2:], atol=0.5 / 256)
    assert back[1, 1] == pytest.approx(1 / 256)


@pytest.mark.parametrize("extension", [".pfm", ".png", ".npy"])
def test_read_and_write_disparity_dispatch(tmp_path, extension):
    disp = np.abs(_array((4, 5))) % 100
    disp[2, 3] = np.nan
    path = tmp_path / f"d{extension}"
    write_disparity(path, disp)
    back = read_disparity(path)
    assert back.dtype == np.float32 and back.shape == disp.shape
    np.testing.assert_array_equal(np.isnan(back), np.isnan(disp))
    np.testing.assert_allclose(back, disp, atol=0.5 / 256)


def test_read_disparity_turns_inf_into_nan(tmp_path):
    disp = np.ones((3, 3), np.float32)
    disp[1, 1] = np.inf
    write_pfm(tmp_path / "disp0GT.pfm", disp)
    assert np.isnan(read_disparity(tmp_path / "disp0GT.pfm")[1, 1])


def test_bad_disparity_files_name_the_file(tmp_path):
    missing = tmp_path / "missing.pfm"
    with pytest.raises(FileNotFoundError, match="missing.pfm"):
        read_pfm(missing)
    (tmp_path / "magic.pfm").write_bytes(b"P6\n2 2\n255\n" + bytes(12))
    with pytest.raises(ValueError, match="magic.pfm.*not a PFM"):
        read_pfm(tmp_path / "magic.pfm")
    (tmp_path / "header.pfm").write_bytes(b"Pf\ntwo 2\n-1.0\n" + bytes(16))
    with pytest.raises(ValueError, match="header.pfm.*corrupt PFM header"):
        read_pfm(tmp_path / "header.pfm")
    (tmp_path / "short.pfm").write_bytes(b"Pf\n4 4\n-1.0\n" + bytes(60))
    with pytest.raises(ValueError, match="short.pfm.*truncated"):
        read_pfm(tmp_path / "short.pfm")
    write_pfm(tmp_path / "flow.pfm", np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ValueError, match="flow.pfm.*1 channel"):
        read_disparity(tmp_path / "flow.pfm")
    with pytest.raises(ValueError, match=r"d\.tif.*unknown disparity format"):
        read_disparity(tmp_path / "d.tif")
    write_image(tmp_path / "rgb.png", np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(ValueError, match="rgb.png.*uint16"):
        read_kitti_disparity(tmp_path / "rgb.png")
    with pytest.raises(ValueError, match="bad.pfm.*H x W or H x W x 3"):
        write_pfm(tmp_path / "bad.pfm", np.zeros((2, 2, 2)))


@pytest.mark.parametrize("value, message", [(np.inf, "inf"), (-1.0, "negative"),
                                            (300.0, "<= 255")])
def test_kitti_png_refuses_values_it_cannot_hold(tmp_path, value, message):
    disp = np.ones((3, 3), np.float32)
    disp[0, 0] = value
    with pytest.raises(ValueError, match=f"k.png.*{message}"):
        write_kitti_disparity(tmp_path / "k.png", disp)
    assert not (tmp_path / "k.png").exists()


def test_images_and_pairs(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (4, 6, 3), dtype=np.uint8)
    write_image(tmp_path / "l.png", image)
    write_image(tmp_path / "r.png", image[:, ::-1])
    left, right = read_pair(tmp_path / "l.png", tmp_path / "r.png")
    np.testing.assert_array_equal(left, image)
    np.testing.assert_array_equal(right, image[:, ::-1])
    with pytest.raises(FileNotFoundError, match="nothere.png"):
        read_image(tmp_path / "nothere.png")
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(ValueError, match="text.png.*cannot read"):
        read_image(tmp_path / "text.png")
    write_image(tmp_path / "small.png", image[:3])
    with pytest.raises(ValueError, match="l.png.*small.png"):
        read_pair(tmp_path / "l.png", tmp_path / "small.png")


def test_colorize_disparity(tmp_path):
    disp = np.array([[0.0, 5.0, 10.0, np.nan]], np.float32)
    picture = colorize_disparity(disp)
    assert picture.shape == (1, 4, 3) and picture.dtype == np.uint8
    assert (picture[0, 3] == 0).all()  # NaN black
    assert picture[0, 0, 0] > picture[0, 0, 2] and picture[0, 2, 2] > picture[0, 2, 0]  # blue..red
    np.testing.assert_array_equal(colorize_disparity(disp, max_disp=20.0)[0, 2], picture[0, 1])
    write_disparity_png(tmp_path / "view.png", disp)
    assert read_image(tmp_path / "view.png").shape == (1, 4, 3)
