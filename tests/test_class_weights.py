"""Known-answer tests of the VAE's per-class pixel weights."""

import numpy as np
import pytest
import torch

from edgedrive.train.class_weights import (
    class_frequencies,
    class_weights,
    colour_codes,
    per_class_squared_error,
    pixel_weights,
)
from edgedrive.train.vae import vae_loss

RED, GREEN, BLUE = (255, 0, 0), (0, 255, 0), (0, 0, 255)


def frames_of(rows):
    return np.array(rows, dtype=np.uint8)


def test_colour_codes():
    assert colour_codes([RED, (1, 2, 3)]).tolist() == [255 * 65536, 65536 + 2 * 256 + 3]


def test_class_frequencies_counts_each_colour_and_ignores_others():
    # one frame of 2x2: three red pixels, one white (outside the palette)
    f = frames_of([[[RED, RED], [RED, (255, 255, 255)]]])
    assert class_frequencies(f, [RED, GREEN]).tolist() == [0.75, 0.0]


def test_class_frequencies_chunks_agree():
    rng = np.random.default_rng(0)
    palette = [RED, GREEN, BLUE]
    f = np.array(palette, dtype=np.uint8)[rng.integers(0, 3, size=(7, 4, 5))]
    assert np.allclose(class_frequencies(f, palette, chunk=2), class_frequencies(f, palette, chunk=100))
    assert class_frequencies(f, palette).sum() == pytest.approx(1.0)


def test_class_frequencies_rejects_wrong_shape():
    with pytest.raises(ValueError, match="N, H, W, 3"):
        class_frequencies(np.zeros((4, 4, 3), np.uint8), [RED])


def test_class_weights_power_zero_is_plain_mse():
    assert class_weights([0.9, 0.1], 0.0).tolist() == [1.0, 1.0]


def test_class_weights_hand_computed():
    # f = (0.81, 0.09, 0.01, 0.09 left to colours outside the palette), power 0.5:
    # raw = 1/0.9, 1/0.3, 1/0.1; Σ f·raw = 0.9 + 0.3 + 0.1 = 1.3; scale = Σ f / 1.3 = 0.91 / 1.3 = 0.7
    w = class_weights([0.81, 0.09, 0.01], 0.5)
    assert w == pytest.approx([0.7 / 0.9, 0.7 / 0.3, 0.7 / 0.1])
    assert float(np.dot([0.81, 0.09, 0.01], w)) == pytest.approx(0.91)  # mean weight unchanged


def test_class_weights_absent_class_is_finite():
    w = class_weights([1.0, 0.0], 1.0)
    assert np.isfinite(w).all() and w[1] > w[0]


def test_class_weights_no_class_present_keeps_weight_one():
    assert class_weights([0.0, 0.0], 0.5).tolist() == [1.0, 1.0]


@pytest.mark.parametrize("freq, power", [([0.5, -0.1], 0.5), ([0.8, 0.7], 0.5), ([0.5, 0.5], -1.0)])
def test_class_weights_rejects_bad_input(freq, power):
    with pytest.raises(ValueError):
        class_weights(freq, power)


def test_pixel_weights_maps_classes_and_leaves_others_at_one():
    f = torch.from_numpy(frames_of([[[RED, GREEN], [BLUE, (9, 9, 9)]]]))
    w = pixel_weights(f, torch.from_numpy(colour_codes([RED, GREEN, BLUE])), torch.tensor([0.5, 2.0, 8.0]))
    assert w.tolist() == [[[0.5, 2.0], [8.0, 1.0]]]


def test_weighted_vae_loss_hand_computed():
    recon = torch.zeros(1, 3, 1, 2)
    target = torch.ones(1, 3, 1, 2)  # error 1 per value: 3 per pixel
    mu = logvar = torch.zeros(1, 2)
    _, mse, _ = vae_loss(recon, target, mu, logvar, 1.0, torch.tensor([[[2.0, 0.5]]]))
    assert mse.item() == pytest.approx(3 * 2.0 + 3 * 0.5)
    with pytest.raises(ValueError, match="pixel_weight"):
        vae_loss(recon, target, mu, logvar, 1.0, torch.ones(1, 2, 1))


def test_per_class_squared_error():
    frames = torch.from_numpy(frames_of([[[RED, GREEN]]]))  # (1, 1, 2, 3)
    recon = torch.zeros(1, 3, 1, 2)  # black: red pixel error 1, green pixel error 1
    recon[0, 0, 0, 0] = 1.0  # the red pixel exactly right
    err, px = per_class_squared_error(recon, frames, torch.from_numpy(colour_codes([RED, GREEN, BLUE])))
    assert err.tolist() == pytest.approx([0.0, 1.0, 0.0])
    assert px.tolist() == [1.0, 1.0, 0.0]
