"""Reading keyframes: CSV layouts, BVH against SciPy's Euler angles, every error."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from quatjax import io


def write(tmp_path, text, name="k.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_both_layouts_agree(tmp_path):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    t = np.arange(5) * 0.5
    wxyz = "t,w,x,y,z\n" + "".join(
        f"{a},{b},{c},{d},{e}\n" for a, (b, c, d, e) in zip(t, q, strict=True)
    )
    xyzw = "# comment\n\nt,x,y,z,w\n" + "".join(
        f"{a},{c},{d},{e},{b}\n" for a, (b, c, d, e) in zip(t, q, strict=True)
    )
    k1 = io.read_csv(write(tmp_path, wxyz, "a.csv"))
    k2 = io.read_csv(write(tmp_path, xyzw, "b.csv"))
    np.testing.assert_allclose(k1.keys, q / np.linalg.norm(q, axis=-1, keepdims=True))
    np.testing.assert_allclose(k1.keys, k2.keys)
    np.testing.assert_allclose(k1.times, t)
    # as a spreadsheet saves it: a byte-order mark and CRLF line ends
    path = tmp_path / "c.csv"
    path.write_bytes(b"\xef\xbb\xbf" + wxyz.replace("\n", "\r\n").encode())
    k3 = io.read_csv(path)
    np.testing.assert_array_equal(k3.keys, k1.keys)
    np.testing.assert_array_equal(k3.times, k1.times)


def test_bundled_example():
    k = io.read_csv(io.example_path())
    assert k.keys.shape == (8, 4)
    np.testing.assert_allclose(np.linalg.norm(k.keys, axis=-1), 1.0, atol=1e-12)


@pytest.mark.parametrize("name", ["mocapbank_clip.bvh", "mixamo_clip.bvh"])
def test_bvh_matches_scipy_intrinsic_euler(name):
    clip = io.read_bvh(io.example_path(f"mocap/{name}"))
    assert clip.quaternions.shape[1] == len(clip.joints) == len(clip.sequences)
    # re-read the raw channels independently and convert with SciPy
    lines = open(clip.path).read().splitlines()
    start = next(i for i, s in enumerate(lines) if s.startswith("Frame Time")) + 1
    data = np.array([[float(v) for v in s.split()] for s in lines[start:] if s.strip()])
    channels = " ".join(lines[:start]).split()
    names, k = [], 0
    while k < len(channels):
        if channels[k] == "CHANNELS":
            count = int(channels[k + 1])
            names += channels[k + 2 : k + 2 + count]
            k += 2 + count
        else:
            k += 1
    rot = [i for i, c in enumerate(names) if c.endswith("rotation")]
    for j, seq in enumerate(clip.sequences):
        cols = rot[3 * j : 3 * j + 3]
        assert seq == "".join(names[c][0] for c in cols)
        ref = R.from_euler(seq, data[:, cols], degrees=True).as_quat(scalar_first=True)
        q = clip.quaternions[:, j]
        np.testing.assert_allclose(np.abs(np.sum(q * ref, -1)), 1.0, atol=1e-12)
    assert clip.frame_time > 0 and clip.quaternions.shape[0] == data.shape[0]


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty file"),
        ("a,b,c\n0,1,0,0,0\n", r"k.csv:1: header 'a,b,c'"),
        ("t,w,x,y,z\n0,1,0,0,0\n1,1,0,0\n", r"k.csv:3: expected 5 columns"),
        ("t,w,x,y,z\n0,1,0,0,0\n1,one,0,0,0\n", r"k.csv:3: column 'w': 'one' is not a number"),
        ("t,w,x,y,z\n0,1,0,0,0\n1,nan,0,0,0\n", r"k.csv:3: column 'w': 'nan' is not finite"),
        ("t,w,x,y,z\n0,1,0,0,0\n0,1,0,0,0\n", r"k.csv:3: time 0 is repeated"),
        ("t,w,x,y,z\n1,1,0,0,0\n0,1,0,0,0\n", r"k.csv:3: time 0 is decreasing"),
        ("t,w,x,y,z\n0,1,0,0,0\n1,0,0,0,0\n", r"k.csv:3: zero quaternion"),
        ("t,w,x,y,z\n0,1,0,0,0\n", "at least 2 keyframes"),
    ],
)
def test_csv_errors(tmp_path, text, match):
    with pytest.raises(io.KeyframeError, match=match):
        io.read_csv(write(tmp_path, text))


BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 1 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 1 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
0 0 0 10 20 30 1 2 3
0 0 0 11 21 31 4 5 6
"""


def test_bvh_small_and_errors(tmp_path):
    clip = io.read_bvh(write(tmp_path, BVH, "a.bvh"))
    assert clip.joints == ("Hips", "Chest") and clip.sequences == ("ZXY", "ZXY")
    np.testing.assert_allclose(clip.times, [0.0, 0.5])
    ref = R.from_euler("ZXY", [10, 20, 30], degrees=True).as_quat(scalar_first=True)
    np.testing.assert_allclose(clip.joint("Hips")[0], ref, atol=1e-15)
    with pytest.raises(io.KeyframeError, match="unknown joint 'Neck'; the file has Hips, Chest"):
        clip.joint("Neck")
    bad = {
        BVH.replace("0 0 0 11 21 31 4 5 6", "0 0 0 11 21 31 4 5"): r"a.bvh:20: expected 9",
        BVH.replace("0 0 0 11 21 31 4 5 6", "0 0 0 11 x 31 4 5 6"): r"a.bvh:20: channel value",
        BVH.replace("Frames: 2", "Frames: 3"): "header says 3 frames, found 2",
        BVH.replace("Frame Time: 0.5", "Frame Time: 0"): "Frame Time must be positive",
        BVH.replace("MOTION", "MOTIONLESS").replace("Frames: 2\n", ""): "no MOTION section",
        BVH.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Zrotation"): r"a.bvh:9: CHANNELS 4",
    }
    for text, match in bad.items():
        with pytest.raises(io.KeyframeError, match=match):
            io.read_bvh(write(tmp_path, text, "a.bvh"))


def test_missing_file_and_read_keyframes(tmp_path):
    with pytest.raises(io.KeyframeError, match="no such file"):
        io.read_keyframes(tmp_path / "none.csv")
    with pytest.raises(io.KeyframeError, match="BVH files only"):
        io.read_keyframes(io.example_path(), joint="Hips")
    t, k, names = io.read_keyframes(write(tmp_path, BVH, "a.bvh"), joint="Chest")
    assert k.shape == (1, 2, 4) and names == ("Chest",)
    with pytest.raises(FileNotFoundError):
        io.example_path("nothing.csv")
