import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from plyfile import PlyData, PlyElement

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.ply import read_ply, write_ply
from test_gaussians import random_cloud


def inria_names(k: int) -> list[str]:
    """The INRIA 3DGS PLY's vertex properties for ``k`` SH coefficients per channel, in the file's order."""
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(3 * (k - 1))]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def write_inria_with_plyfile(path, n=20, degree=3, seed=0, text=False, extra=()):
    """An independent writer: the INRIA layout through plyfile, as 3DGS's own code does."""
    rng = np.random.default_rng(seed)
    names = inria_names((degree + 1) ** 2) + list(extra)
    data = np.empty(n, dtype=[(name, "f4") for name in names])
    for name in names:
        data[name] = rng.normal(size=n).astype(np.float32)
    for a in ("nx", "ny", "nz"):
        data[a] = 0
    PlyData([PlyElement.describe(data, "vertex")], text=text).write(str(path))
    return data


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_reads_independent_inria_file_and_round_trips_bytes(tmp_path, degree):
    src = tmp_path / "in.ply"
    data = write_inria_with_plyfile(src, degree=degree, extra=("feat_0", "feat_1"))
    cloud = read_ply(src)
    k = (degree + 1) ** 2
    assert len(cloud) == 20 and cloud.sh_degree == degree
    np.testing.assert_array_equal(cloud.means.numpy()[:, 1], data["y"])
    # f_rest is channel-major: f_rest_{c*(k-1) + j} is coefficient j+1 of channel c
    if degree:
        np.testing.assert_array_equal(cloud.sh.numpy()[:, 1, 2], data[f"f_rest_{2 * (k - 1)}"])
    np.testing.assert_array_equal(cloud.extras["feat"].numpy()[:, 1], data["feat_1"])
    out = tmp_path / "out.ply"
    write_ply(out, cloud)
    assert out.read_bytes() == src.read_bytes()


def test_ascii_input_reads_the_same(tmp_path):
    write_inria_with_plyfile(tmp_path / "b.ply", seed=3)
    write_inria_with_plyfile(tmp_path / "a.ply", seed=3, text=True)
    a, b = read_ply(tmp_path / "a.ply"), read_ply(tmp_path / "b.ply")
    torch.testing.assert_close(a.sh, b.sh)
    torch.testing.assert_close(a.quats, b.quats)


def test_our_cloud_round_trips_exactly(tmp_path):
    cloud = random_cloud(30, dtype=torch.float32)
    cloud.extras["label"] = torch.arange(30, dtype=torch.uint8)
    cloud.extras["affinity"] = torch.randn(30, 32)
    write_ply(tmp_path / "c.ply", cloud)
    back = read_ply(tmp_path / "c.ply")
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(back, name), getattr(cloud, name)), name
    assert set(back.extras) == set(cloud.extras)
    for name, value in cloud.extras.items():
        assert torch.equal(back.extras[name], value), name
    write_ply(tmp_path / "d.ply", back)
    assert (tmp_path / "d.ply").read_bytes() == (tmp_path / "c.ply").read_bytes()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.replace(b"property float opacity\n", b""), "missing field 'opacity'"),
        (lambda d: d.replace(b"property float f_rest_44\n", b""), "f_rest"),
        (lambda d: d.replace(b"element vertex 20", b"element vertex 0"), "zero vertices"),
        (lambda d: d[: len(d) - 100], "truncated"),
        (lambda d: b"solid cube\n" + d, "not a PLY"),
    ],
)
def test_bad_files_name_the_file_and_problem(tmp_path, mutate, message):
    src = tmp_path / "in.ply"
    write_inria_with_plyfile(src)
    bad = tmp_path / "bad.ply"
    bad.write_bytes(mutate(src.read_bytes()))
    with pytest.raises(UserError) as e:
        read_ply(bad)
    assert message in str(e.value) and str(bad) in str(e.value)
    assert "\n" not in str(e.value)


def test_nan_values_are_rejected(tmp_path):
    src = tmp_path / "nan.ply"
    data = write_inria_with_plyfile(src)
    data["scale_1"][3] = np.nan
    PlyData([PlyElement.describe(data, "vertex")]).write(str(src))
    with pytest.raises(UserError, match="scale_1"):
        read_ply(src)


def test_non_finite_gaussians_are_never_written_and_an_old_file_survives(tmp_path):
    out = tmp_path / "scene.ply"
    good = random_cloud(12, seed=1).without_extras()
    write_ply(out, good)
    before = out.read_bytes()
    bad = random_cloud(12, seed=2).without_extras()
    bad.opacity_logits[7] = float("nan")
    with pytest.raises(UserError, match=r"opacity.*row 7 of 12"):
        write_ply(out, bad)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["scene.ply"]


@pytest.fixture(scope="module")
def good_ply_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("fuzz") / "good.ply"
    write_inria_with_plyfile(p, n=4, degree=1)
    return p.read_bytes()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_files_raise_only_user_error(tmp_path_factory, good_ply_bytes, data):
    raw = bytearray(good_ply_bytes)
    header_end = raw.index(b"end_header") + len(b"end_header\n")
    kind = data.draw(st.sampled_from(["flip", "insert", "delete", "header_token", "truncate"]))
    if kind == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    elif kind == "insert":
        i = data.draw(st.integers(0, header_end))
        raw[i:i] = data.draw(st.binary(min_size=1, max_size=20))
    elif kind == "delete":
        i = data.draw(st.integers(0, len(raw) - 1))
        del raw[i : i + data.draw(st.integers(1, 40))]
    elif kind == "header_token":
        lines = bytes(raw[:header_end]).split(b"\n")
        j = data.draw(st.integers(0, len(lines) - 1))
        lines[j] = data.draw(st.sampled_from([b"element vertex 99999999999", b"format ascii 1.0",
                                              b"property list uchar int x", b"format binary_big_endian 1.0",
                                              b"property float x", b"element face 3", b""]))
        raw = bytearray(b"\n".join(lines)) + raw[header_end:]
    else:
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    path = tmp_path_factory.mktemp("m") / "m.ply"
    path.write_bytes(bytes(raw))
    try:
        read_ply(path)
    except UserError:
        pass


def test_dgs_info_on_inria_ply(tmp_path):
    src = tmp_path / "scene.ply"
    write_inria_with_plyfile(src, n=37, degree=2)
    out = subprocess.run([sys.executable, "-m", "decoupled_gaussian.cli", "info", str(src)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "Gaussians: 37" in out.stdout and "SH degree: 2" in out.stdout
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    out = subprocess.run([sys.executable, "-m", "decoupled_gaussian.cli", "info", str(bad)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "Traceback" not in out.stderr and str(bad) in out.stderr
