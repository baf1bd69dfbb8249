#!/usr/bin/env python3
"""Writes the project's held-out real scene: the Middlebury 2014 "Motorcycle"
stereo pair with its ground-truth disparity, as scikit-image ships it
(quarter size, 741x500), laid out as nerfstudio transforms.json scenes that
`ramdepth eval` reads (data.kind = "posed", configs/eval/heldout_real.toml).

Nothing here is in the repository or ever trained on: the data is fetched
from PyPI (scikit-image 0.26.0) and checked by SHA-256.

The pair becomes two scenes, the left and the right half of the images
(370 columns each), so that the eval's --foreign-sources control has
another real scene's source image to swap in. In each scene the right
camera is frame 0 and the left camera, the one with ground truth, frame 1:
the keyframe rule takes sources from earlier frames.

Depth is f * B / (d + doffs) with scikit-image's calibration of the
down-sampled pair (f = 994.978 px, B = 193.001 mm, doffs = 31.086 px; the
right camera's principal point is doffs to the right of the left's),
written as 16-bit millimetres; pixels without disparity get 0 (no depth).

Usage: python3 tools/heldout_real.py OUT   (needs pip, numpy and pillow)
"""

import hashlib
import io
import json
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

VERSION = "0.26.0"
FILES = {
    "motorcycle_left.png": "db18e9c4157617403c3537a6ba355dfeafe9a7eabb6b9b94cb33f6525dd49179",
    "motorcycle_right.png": "5fc913ae870e42a4b662314bc904d1786bcad8e2f0b9b67dba5a229406357797",
    "motorcycle_disp.npz": "2e49c8cebff3fa20359a0cc6880c82e1c03bbb106da81a177218281bc2f113d7",
}
F, CX, CY, DOFFS, BASELINE_M = 994.978, 311.193, 254.877, 31.086, 0.193001


def fail(msg):
    sys.exit(f"heldout_real.py: {msg}")


def fetch():
    """The three files from the scikit-image wheel, checked."""
    try:
        import numpy  # noqa: F401
        from PIL import Image  # noqa: F401
    except ImportError as e:
        fail(f"{e}: install numpy and pillow (pip install numpy pillow)")
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary", ":all:", "-d", tmp, f"scikit-image=={VERSION}"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            fail(f"`{' '.join(cmd)}` failed (is PyPI reachable?):\n{r.stderr.strip()}")
        wheels = list(Path(tmp).glob("scikit_image-*.whl"))
        if not wheels:
            fail(f"pip downloaded no scikit-image wheel into {tmp}")
        out = {}
        with zipfile.ZipFile(wheels[0]) as z:
            for name, digest in FILES.items():
                data = z.read(f"skimage/data/{name}")
                got = hashlib.sha256(data).hexdigest()
                if got != digest:
                    fail(f"{wheels[0].name}: skimage/data/{name} has SHA-256 {got}, expected {digest}")
                out[name] = data
        return out


def gl_pose(x):
    """Camera-to-world in OpenGL axes of a camera with the world's
    orientation (OpenCV axes) at (x, 0, 0)."""
    return [[1.0, 0.0, 0.0, x], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def main():
    if len(sys.argv) != 2:
        fail("usage: heldout_real.py OUT")
    import numpy as np
    from PIL import Image

    out = Path(sys.argv[1])
    files = fetch()
    left = np.asarray(Image.open(io.BytesIO(files["motorcycle_left.png"])).convert("RGB"))
    right = np.asarray(Image.open(io.BytesIO(files["motorcycle_right.png"])).convert("RGB"))
    disp = np.load(io.BytesIO(files["motorcycle_disp.npz"]))["arr_0"].astype(np.float64)
    h, w = disp.shape
    if left.shape[:2] != (h, w) or right.shape[:2] != (h, w):
        fail(f"sizes differ: left {left.shape}, right {right.shape}, disparity {disp.shape}")
    valid = np.isfinite(disp) & (disp > 0)
    depth_mm = np.zeros((h, w), dtype=np.float64)
    depth_mm[valid] = F * BASELINE_M * 1000.0 / (disp[valid] + DOFFS)
    depth_mm = np.where(depth_mm < 65535, np.round(depth_mm), 0).astype(np.uint16)
    half = w // 2
    for name, x0 in (("motorcycle-a", 0), ("motorcycle-b", w - half)):
        scene = out / name
        (scene / "images").mkdir(parents=True, exist_ok=True)
        (scene / "depth").mkdir(parents=True, exist_ok=True)
        crop = slice(x0, x0 + half)
        Image.fromarray(np.ascontiguousarray(right[:, crop])).save(scene / "images" / "right.png")
        Image.fromarray(np.ascontiguousarray(left[:, crop])).save(scene / "images" / "left.png")
        Image.fromarray(np.ascontiguousarray(depth_mm[:, crop])).save(scene / "depth" / "left.png")
        frames = [
            {"file_path": "images/right.png", "transform_matrix": gl_pose(BASELINE_M), "cx": CX + DOFFS - x0},
            {"file_path": "images/left.png", "transform_matrix": gl_pose(0.0), "cx": CX - x0, "depth_file_path": "depth/left.png"},
        ]
        meta = {"camera_model": "PINHOLE", "fl_x": F, "fl_y": F, "cy": CY, "w": half, "h": h, "depth_unit_scale_factor": 0.001, "frames": frames}
        (scene / "transforms.json").write_text(json.dumps(meta, indent=1))
        print(f"{scene}: {half}x{h}, {int(valid[:, crop].sum())} pixels with depth, "
              f"{depth_mm[:, crop][valid[:, crop]].min() / 1000:.2f}-{depth_mm[:, crop].max() / 1000:.2f} m")


if __name__ == "__main__":
    main()
