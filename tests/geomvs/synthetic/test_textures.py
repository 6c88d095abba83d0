import numpy as np
import pytest

from geomvs.synthetic.textures import (
    SAMPLE_IMAGES,
    Texture,
    checker_texture,
    constant_texture,
    image_texture,
    noise_texture,
    random_texture,
)


def _naive_bilinear(image, u, v):
    size = image.shape[0]
    x, y = u * size - 0.5, v * size - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0
    out = np.zeros(3)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            out += wy * wx * image[(y0 + dy) % size, (x0 + dx) % size]
    return out


@pytest.mark.parametrize("name", SAMPLE_IMAGES)
def test_every_sample_image_loads_offline(name):
    tex = image_texture(name, size=32)
    assert tex.image.shape == (32, 32, 3)
    assert tex.image.dtype == np.float64
    assert 0.0 <= tex.image.min() and tex.image.max() <= 1.0
    assert tex.image.std() > 0.01


def test_image_texture_tint_and_errors():
    plain = image_texture("camera", size=16)
    tinted = image_texture("camera", size=16, tint=(1.0, 0.5, 0.0))
    np.testing.assert_allclose(tinted.image[..., 1], 0.5 * plain.image[..., 1])
    assert np.all(tinted.image[..., 2] == 0)
    with pytest.raises(ValueError, match="name: expected one of"):
        image_texture("lily")
    with pytest.raises(ValueError, match="power of two"):
        image_texture("camera", size=48)
    with pytest.raises(ValueError, match="tint"):
        image_texture("camera", size=16, tint=(2.0, 0.0, 0.0))


def test_texture_validation():
    with pytest.raises(ValueError, match=r"\(S, S, 3\)"):
        Texture(np.zeros((4, 8, 3)))
    with pytest.raises(ValueError, match="power-of-two"):
        Texture(np.zeros((6, 6, 3)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        Texture(np.full((4, 4, 3), 1.5))
    with pytest.raises(ValueError, match="color"):
        constant_texture((0.5, 0.5))


@pytest.mark.parametrize("count", [0, 1, 7])
def test_sample_cardinality(count):
    tex = noise_texture(0, size=16)
    uv = np.random.default_rng(0).random((count, 2))
    assert tex.sample(uv).shape == (count, 3)
    assert tex.sample(uv, np.full(count, 1.5)).shape == (count, 3)


def test_sample_matches_naive_bilinear_with_wrap():
    tex = noise_texture(3, size=16)
    uv = np.random.default_rng(1).uniform(-3.0, 3.0, (50, 2))
    expected = np.stack([_naive_bilinear(tex.image, u, v) for u, v in uv])
    np.testing.assert_allclose(tex.sample(uv), expected, atol=1e-12)
    np.testing.assert_allclose(tex.sample(uv + np.array([2.0, -5.0])), expected, atol=1e-9)


def test_sample_at_texel_centre_is_the_texel():
    tex = noise_texture(4, size=8)
    j, i = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    uv = np.stack([(i.ravel() + 0.5) / 8, (j.ravel() + 0.5) / 8], axis=1)
    np.testing.assert_allclose(tex.sample(uv), tex.image.reshape(-1, 3), atol=1e-12)


def test_mip_levels_and_trilinear_blend():
    tex = noise_texture(5, size=16)
    img = tex.image
    np.testing.assert_allclose(tex.level(1), 0.25 * (img[::2, ::2] + img[1::2, ::2] + img[::2, 1::2] + img[1::2, 1::2]))
    assert tex.num_levels == 5 and tex.level(4).shape == (1, 1, 3)
    uv = np.random.default_rng(2).random((20, 2))
    np.testing.assert_allclose(tex.sample(uv, 0.0), tex.sample(uv))
    np.testing.assert_allclose(tex.sample(uv, 0.25), 0.75 * tex.sample(uv) + 0.25 * tex.sample(uv, 1.0), atol=1e-12)
    # Beyond the pyramid everything is the mean colour.
    np.testing.assert_allclose(tex.sample(uv, 99.0), np.broadcast_to(img.mean(axis=(0, 1)), (20, 3)), atol=1e-12)


def test_noise_is_deterministic_in_range_and_tileable():
    a, b, c = noise_texture(7, size=64), noise_texture(7, size=64), noise_texture(8, size=64)
    np.testing.assert_array_equal(a.image, b.image)
    assert np.abs(a.image - c.image).max() > 0.1
    assert a.image.min() >= 0.0 and a.image.max() <= 1.0
    inner = np.abs(np.diff(a.image, axis=1)).mean()
    seam = np.abs(a.image[:, 0] - a.image[:, -1]).mean()
    assert seam < 3.0 * inner
    grey = noise_texture(7, size=16, colorful=False).image
    np.testing.assert_array_equal(grey[..., 0], grey[..., 2])
    with pytest.raises(ValueError, match="octaves"):
        noise_texture(0, octaves=0)
    with pytest.raises(ValueError, match="persistence"):
        noise_texture(0, persistence=1.5)


def test_checker_and_constant():
    tex = checker_texture(size=8, squares=4, colors=((0, 0, 0), (1, 1, 1)))
    expected = ((np.arange(8)[:, None] // 2 + np.arange(8)[None, :] // 2) % 2).astype(float)
    np.testing.assert_array_equal(tex.image[..., 0], expected)
    with pytest.raises(ValueError, match="squares"):
        checker_texture(size=8, squares=16)
    const = constant_texture((0.2, 0.4, 0.6))
    uv = np.random.default_rng(3).uniform(-10, 10, (9, 2))
    np.testing.assert_allclose(const.sample(uv, np.linspace(0, 3, 9)), np.tile([0.2, 0.4, 0.6], (9, 1)))


def test_random_texture_deterministic():
    np.testing.assert_array_equal(random_texture(11, size=32).image, random_texture(11, size=32).image)
    images = [random_texture(s, size=32).image for s in range(6)]
    assert any(np.abs(images[0] - other).max() > 0.05 for other in images[1:])


def _kind(texture: Texture) -> str:
    return "checker" if texture.name.startswith("checker") else "noise" if texture.name.startswith("noise") else "image"


def test_random_texture_default_share_draws_the_released_textures():
    # Names drawn by the release before checker_share existed: the data sets written then stay reproducible.
    released = ["noise1097657232", "moon", "coffee", "chelsea", "checker16", "noise48647418", "grass",
                "noise1469265226", "rocket", "noise2063827472", "checker16", "coins"]
    assert [random_texture(seed, size=32).name for seed in range(12)] == released
    assert [random_texture(seed, size=32, checker_share=0.1).name for seed in range(12)] == released


def test_random_texture_checker_share():
    seeds = range(400)
    assert {_kind(random_texture(s, size=32, checker_share=1.0)) for s in seeds} == {"checker"}
    assert "checker" not in {_kind(random_texture(s, size=32, checker_share=0.0)) for s in seeds}
    kinds = [_kind(random_texture(s, size=32, checker_share=0.5)) for s in seeds]
    # Binomial(400, p): mean 400 p, standard deviation <= 10; photographs and noise keep 55 : 35.
    assert abs(kinds.count("checker") - 200) < 40
    assert abs(kinds.count("image") - 200 * 0.55 / 0.9) < 40
    assert abs(kinds.count("noise") - 200 * 0.35 / 0.9) < 40
    for share in (-0.1, 1.5):
        with pytest.raises(ValueError, match="checker_share"):
            random_texture(0, size=32, checker_share=share)
