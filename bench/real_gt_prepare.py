"""Lay out the real sequences with true poses the way bench/sfm_real.py reads them.

The sets are research benchmarks made by others and are not in this repository
(bench/real_gt.md says where they come from, at which commits, and their licence status).
From a checkout of each source repository, this writes what the bench reads under
``OUT`` (default ../shared/data/sfm_gt):

    python bench/real_gt_prepare.py temple  SRC/Structure-From-Motion/templeRing  [OUT]
    python bench/real_gt_prepare.py strecha SRC/SfM_quality_evaluation/Benchmarking_Camera_Calibration_2008/Herz-Jesus-P25 [OUT]
    python bench/real_gt_prepare.py strecha SRC/.../castle-P30 [OUT]
    python bench/real_gt_prepare.py strecha SRC/.../fountain-P11 [OUT]
    python bench/real_gt_prepare.py strecha SRC/.../entry-P10 [OUT]

- ``temple``: that repository stores the Middlebury images turned 90° (480×640). They are
  turned back losslessly to the 640×480 that ``templeR_par.txt`` describes: templeR0001–0031
  by −90°, 0032–0047 (the gantry's +82° configuration, turned 180° in the image plane
  against the others, as the Middlebury README says) by +90°. The GT files are copied.
- ``strecha``: each 3072×2048 image is scaled by exactly 3/8 to 1152×768 (Pillow's Lanczos)
  and its ``.camera`` file (K; distortion, all 0; R camera→world; centre C; size) becomes a
  line ``name fx fy cx cy r11 … r33 t1 t2 t3`` of ``gt_world_to_cam_1152x768.txt``
  (R′ = Rᵀ, t = −Rᵀ C; f′ = 3/8 f, c′ = 3/8 (c + 0.5) − 0.5).

Both then check the GT against the images: SIFT matches between consecutive files against
the epipolar lines the true poses give (the median distance was 0.07–0.41 px wherever the
two views overlap).
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCALE = 3 / 8


def epipolar_check(images: list[Path], Ks: list, Rs: list, ts: list) -> list[float]:
    """Median distance (px) of SIFT matches between consecutive images to the true epipolar lines."""
    sift, medians = cv2.SIFT_create(4000), []
    for a, b in zip(range(len(images) - 1), range(1, len(images))):
        ka, da = sift.detectAndCompute(cv2.imread(str(images[a]), cv2.IMREAD_GRAYSCALE), None)
        kb, db = sift.detectAndCompute(cv2.imread(str(images[b]), cv2.IMREAD_GRAYSCALE), None)
        good = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.7 * n.distance]
        xa = np.array([(*ka[m.queryIdx].pt, 1.0) for m in good])
        xb = np.array([(*kb[m.trainIdx].pt, 1.0) for m in good])
        R = Rs[b] @ Rs[a].T
        t = ts[b] - R @ ts[a]
        skew = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = np.linalg.inv(Ks[b]).T @ skew @ R @ np.linalg.inv(Ks[a])
        lines = xa @ F.T
        medians.append(float(np.median(np.abs(np.sum(xb * lines, 1)) / np.hypot(lines[:, 0], lines[:, 1]))))
    return medians


def temple(src: Path, out: Path) -> list[float]:
    out = out / "templeRing"
    (out / "images").mkdir(parents=True, exist_ok=True)
    for name in ("templeR_par.txt", "templeR_ang.txt", "README.txt"):
        if (src / name).exists():
            shutil.copy(src / name, out / name)
    Ks, Rs, ts, paths = [], [], [], []
    for line in (src / "templeR_par.txt").read_text().split("\n")[1:]:
        if not line.strip():
            continue
        name, *v = line.split()
        image = cv2.imread(str(src / name), cv2.IMREAD_UNCHANGED)
        number = int(name[len("templeR"):-len(".png")])
        upright = np.rot90(image, 3 if number <= 31 else 1)  # np.rot90 turns counter-clockwise
        cv2.imwrite(str(out / "images" / name), upright)
        v = np.array(v, float)
        Ks.append(v[:9].reshape(3, 3)), Rs.append(v[9:18].reshape(3, 3)), ts.append(v[18:21])
        paths.append(out / "images" / name)
    return epipolar_check(paths, Ks, Rs, ts)


def strecha(src: Path, out: Path) -> list[float]:
    from PIL import Image

    out = out / f"strecha_{src.name}"
    (out / "images_1152x768").mkdir(parents=True, exist_ok=True)
    lines, Ks, Rs, ts, paths = [], [], [], [], []
    for camera in sorted((src / "gt_dense_cameras").glob("*.camera")):
        v = np.array(camera.read_text().split(), float)
        K, R_c2w, C = v[:9].reshape(3, 3), v[12:21].reshape(3, 3), v[21:24]
        name = camera.name[:-len(".camera")]
        small = out / "images_1152x768" / Path(name).with_suffix(".png").name
        Image.open(src / "images" / name).resize((1152, 768), Image.LANCZOS).save(small)
        K_small = K.copy()
        K_small[:2, :2] *= SCALE
        K_small[:2, 2] = (K[:2, 2] + 0.5) * SCALE - 0.5
        R, t = R_c2w.T, -R_c2w.T @ C
        lines.append(" ".join([small.name, *(f"{x:.6f}" for x in (K_small[0, 0], K_small[1, 1], K_small[0, 2],
                                                                  K_small[1, 2])),
                               *(f"{x:.9f}" for x in R.ravel()), *(f"{x:.6f}" for x in t)]))
        Ks.append(K_small), Rs.append(R), ts.append(t), paths.append(small)
    (out / "gt_world_to_cam_1152x768.txt").write_text(
        "# image fx fy cx cy r11 r12 r13 r21 r22 r23 r31 r32 r33 t1 t2 t3 ; x_cam = R X_world + t, metres\n"
        + "\n".join(lines) + "\n")
    return epipolar_check(paths, Ks, Rs, ts)


def main() -> int:
    if len(sys.argv) not in (3, 4) or sys.argv[1] not in ("temple", "strecha"):
        print(__doc__)
        return 2
    out = Path(sys.argv[3]) if len(sys.argv) == 4 else ROOT.parent / "shared" / "data" / "sfm_gt"
    medians = (temple if sys.argv[1] == "temple" else strecha)(Path(sys.argv[2]), out)
    close = [m for m in medians if m < 1.0]
    print(f"{len(medians) + 1} images; SIFT matches of consecutive files to the true epipolar lines: "
          f"{len(close)} of {len(medians)} pairs within 1 px (median {min(close):.2f}–{max(close):.2f} px; "
          f"the others are the jumps in file order, views that do not overlap)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
