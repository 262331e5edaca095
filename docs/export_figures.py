"""Copy figures from the executed notebooks' saved outputs into docs/figures for the README.

    python docs/export_figures.py
"""

import base64
import os

import nbformat

HERE = os.path.dirname(os.path.abspath(__file__))
NOTEBOOKS = os.path.join(os.path.dirname(HERE), "notebooks")
# README name -> (notebook, index of the figure among its image outputs)
FIGURES = {
    "curves.png": ("05_curves_through_keyframes.ipynb", 0),
    "julia.png": ("08_quaternion_julia_sets.ipynb", 1),
    "gimbal.png": ("02_matrices_and_euler_angles.ipynb", 2),
    "mocap.png": ("06_motion_capture.ipynb", 1),
}


def images(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            data = out.get("data", {})
            if "image/png" in data:
                yield base64.b64decode(data["image/png"])


def main():
    os.makedirs(os.path.join(HERE, "figures"), exist_ok=True)
    for name, (notebook, index) in FIGURES.items():
        found = list(images(os.path.join(NOTEBOOKS, notebook)))
        if index >= len(found):
            raise SystemExit(f"{notebook} has {len(found)} figures, wanted #{index}")
        with open(os.path.join(HERE, "figures", name), "wb") as f:
            f.write(found[index])
        print("wrote", name)


if __name__ == "__main__":
    main()
