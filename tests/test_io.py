import numpy as np
import pytest
import torch

import torchigd
from torchigd import io


def test_exr_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.normal(size=(7, 11, 3)).astype(np.float32) * 1e3
    img[0, 0] = [np.float32(1e-30), np.float32(-0.0), np.float32(3.4e38)]
    io.write_exr(tmp_path / "a.exr", torch.from_numpy(img))
    back = io.read_exr(tmp_path / "a.exr")
    assert back.dtype == torch.float32 and back.shape == (7, 11, 3)
    assert np.array_equal(back.numpy().view(np.uint32), img.view(np.uint32))


def test_exr_of_a_render(tmp_path, sphere):
    cam = torchigd.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov=40, width=16, height=12)
    img = torchigd.render(sphere, cam, {}, lights=[torchigd.PointLight((1, 1, 4), 10.0)], spp=2)
    io.write_exr(tmp_path / "sub" / "r.exr", img)
    assert torch.equal(io.read_exr(tmp_path / "sub" / "r.exr"), img)


def test_png_tone_mapping(tmp_path):
    from PIL import Image

    img = np.zeros((2, 3, 3), np.float32)
    img[0, 0] = 1.0
    img[0, 1] = 0.5
    img[0, 2] = 7.0  # clipped
    io.write_png(tmp_path / "a.png", img)
    px = np.asarray(Image.open(tmp_path / "a.png"))
    assert px.shape == (2, 3, 3) and px.dtype == np.uint8
    assert px[0, 0, 0] == 255 and px[0, 2, 0] == 255 and px[1, 0, 0] == 0
    assert px[0, 1, 0] == 188  # sRGB(0.5)


def test_signed_colormap_colours():
    v = np.array([[-2.0, 0.0, 2.0]])
    rgb = io.signed_colormap(v, scale=2.0)
    np.testing.assert_allclose(rgb[0, 1], [0.5, 0.5, 0.5])
    assert rgb[0, 2, 0] > rgb[0, 2, 1] and rgb[0, 2, 2] > rgb[0, 2, 1]  # pink: red and blue over green
    assert rgb[0, 0, 2] > rgb[0, 0, 0] and rgb[0, 0].sum() < 1.0          # dark blue
    with pytest.raises(ValueError, match="scale"):
        io.signed_colormap(v, scale=-1)


def test_read_exr_missing_file(tmp_path):
    with pytest.raises(ValueError, match="path"):
        io.read_exr(tmp_path / "nope.exr")
