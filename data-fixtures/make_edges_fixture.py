"""Writes the fixtures of advent-data's `edges` and `boundary` modules: small seeded images
with OpenCV's Canny edge maps of them, and label maps with the boundary maps of BASeg's
`onehot_to_binary_edges` (scipy's distance transform), so that the Rust versions are checked
for exact equality against the implementations the BASeg baseline uses
(crates/advent-data/tests/edges.rs).

Run by hand, never in CI (it needs OpenCV and scipy):

    python -m venv /tmp/cv && /tmp/cv/bin/pip install numpy scipy opencv-python-headless
    /tmp/cv/bin/python data-fixtures/make_edges_fixture.py

It writes, under data-fixtures/edges/ (PNG, lossless, about 40 KB in all):
  img{i}.png            i = 0, 1, 2: seeded RGB images (56x40, 56x40, 47x33): a smooth
                        colour field, flat blobs and rectangles, low-contrast steps (weak
                        edges), a blob that differs in one channel only, sensor noise
  canny{i}.png          cv2.Canny(img, 10, 100) of img{i} (the RGB array as it is decoded,
                        channel 0 = R), 0/255
  canny0_swapped.png    cv2.Canny(img0, 120.9, 30.5): swapped, fractional thresholds
  label{i}.png          seeded label maps of the same sizes: class ids 0..4 in blobs and
                        one-pixel stripes, the ignore id 255 in a patch (and, in label2, in
                        the top-left corner); classes 5.. absent
  bound{i}_r2.png       onehot_to_binary_edges(mask_to_onehot(label, 6), 2, 6), 0/1
  bound{i}_r3.png       the same with radius 3 and 19 classes: the absent classes' all-ones
                        distance transforms reach the two top-left pixels, which shows where
                        those are ignore pixels far from any class (label2)
  versions.txt          versions of numpy, scipy and OpenCV that wrote them
"""

import os

import cv2
import numpy as np
import scipy
from scipy.ndimage import distance_transform_edt

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "edges")
SIZES = [(40, 56), (40, 56), (33, 47)]  # (H, W)


# BASeg's util/edge_utils.py (YangParky/BASeg), re-typed.
def mask_to_onehot(mask, num_classes):
    return np.array([mask == i for i in range(num_classes)]).astype(np.uint8)


def onehot_to_binary_edges(mask, radius, num_classes):
    mask_pad = np.pad(mask, ((0, 0), (1, 1), (1, 1)), mode="constant", constant_values=0)
    edgemap = np.zeros(mask.shape[1:])
    for i in range(num_classes):
        dist = distance_transform_edt(mask_pad[i, :]) + distance_transform_edt(1.0 - mask_pad[i, :])
        dist = dist[1:-1, 1:-1]
        dist[dist > radius] = 0
        edgemap += dist
    return (edgemap > 0).astype(np.uint8)


def ellipse(h, w, rng):
    """A random filled ellipse as a boolean (h, w) mask."""
    cy, cx = rng.uniform(0, h), rng.uniform(0, w)
    ry, rx = rng.uniform(2, h / 3), rng.uniform(2, w / 3)
    y, x = np.mgrid[0:h, 0:w]
    return ((y - cy) / ry) ** 2 + ((x - cx) / rx) ** 2 <= 1.0


def image(h, w, rng):
    small = rng.uniform(40, 200, size=(5, 7, 3)).astype(np.float32)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float64)
    for _ in range(4):
        img[ellipse(h, w, rng)] = rng.uniform(0, 255, size=3)
    for _ in range(2):
        y0, x0 = rng.integers(0, h - 4), rng.integers(0, w - 4)
        img[y0 : y0 + rng.integers(3, h - y0), x0 : x0 + rng.integers(3, w - x0)] += rng.uniform(-60, 60, size=3)
    # Low-contrast steps: Sobel magnitudes between the two thresholds.
    x0 = rng.integers(w // 4, 3 * w // 4)
    img[:, x0:] += rng.uniform(4, 9)
    y0 = rng.integers(h // 4, 3 * h // 4)
    img[y0:, :] -= rng.uniform(4, 9)
    # A blob seen by one channel only.
    img[ellipse(h, w, rng), rng.integers(0, 3)] += 40
    img += rng.normal(0, 1.5, size=img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def label(h, w, rng, corner):
    lab = np.zeros((h, w), np.uint8)
    for _ in range(6):
        lab[ellipse(h, w, rng)] = rng.integers(0, 5)
    lab[rng.integers(0, h), :] = 3  # a one-pixel horizontal stripe
    lab[:, rng.integers(0, w)] = 4  # and a vertical one
    y0, x0 = rng.integers(0, h - 6), rng.integers(0, w - 6)
    lab[y0 : y0 + 5, x0 : x0 + 5] = 255
    if corner:
        lab[:9, :10] = 255  # ignore in the top-left corner, where scipy's artefact shows
    return lab


def save(name, arr):
    if arr.ndim == 3:
        arr = arr[..., ::-1]  # cv2.imwrite takes BGR; the file holds RGB
    assert cv2.imwrite(os.path.join(OUT, name), np.ascontiguousarray(arr), [cv2.IMWRITE_PNG_COMPRESSION, 9])


def main():
    os.makedirs(OUT, exist_ok=True)
    rng = np.random.default_rng(20240611)
    for i, (h, w) in enumerate(SIZES):
        img = image(h, w, rng)
        save(f"img{i}.png", img)
        save(f"canny{i}.png", cv2.Canny(img, 10, 100))
        if i == 0:
            save("canny0_swapped.png", cv2.Canny(img, 120.9, 30.5))
        lab = label(h, w, rng, corner=i == 2)
        save(f"label{i}.png", lab)
        save(f"bound{i}_r2.png", onehot_to_binary_edges(mask_to_onehot(lab, 6), 2, 6))
        save(f"bound{i}_r3.png", onehot_to_binary_edges(mask_to_onehot(lab, 19), 3, 19))
    with open(os.path.join(OUT, "versions.txt"), "w") as f:
        f.write(f"numpy {np.__version__}\nscipy {scipy.__version__}\nopencv {cv2.__version__}\n")


if __name__ == "__main__":
    main()
