"""The 3D drawing: what is drawn is the kinematics (rod lengths, attachment points), and the
`ragnar draw` command."""

import matplotlib
import numpy as np
import pytest
from matplotlib.figure import Figure

import ragnar_jax as rj
from design.cli import main
from design.draw import draw_robot, draw_robot_file, robot_figure, robot_geometry, update_robot

POSES = [(0.1, -0.1, -0.4, 0.1), (0.0, 0.0, -0.45, 0.0), (-0.08, 0.06, -0.5, -0.2)]


def drawn_lines(ax) -> dict:
    """gid -> (n, 3) points of every line drawn on a 3D axes, read back from the artists."""
    out = {}
    for ln in ax.lines:
        gid = ln.get_gid()
        if gid:
            out[gid] = np.stack(ln.get_data_3d(), axis=-1)
    return out


@pytest.mark.parametrize("pose", POSES)
def test_drawn_robot_is_the_kinematics(params, pose):
    ax = draw_robot(params, pose)
    lines = drawn_lines(ax)
    g = params.geometry
    ld, lp = float(g.distal_length), float(g.proximal_length)
    theta = np.asarray(rj.inverse_kinematics(params, np.array(pose)).theta)
    b, c, sub = (np.asarray(v) for v in rj.link_points(params, theta, np.array(pose)))
    for i in range(4):
        arm = lines[f"proximal-{i + 1}"]
        np.testing.assert_allclose(arm[0], np.asarray(g.base)[i], atol=1e-12)
        np.testing.assert_allclose(arm[1], b[i], atol=1e-12)
        assert np.linalg.norm(arm[1] - arm[0]) == pytest.approx(lp, abs=1e-12)
        rods = [lines[f"rod-{i + 1}-{j}"] for j in (1, 2)]
        for rod in rods:  # each rod of the pair has the distal length
            assert np.linalg.norm(rod[1] - rod[0]) == pytest.approx(ld, abs=1e-12)
        # the pair is a parallelogram: parallel rods, centred on the elbow and the attachment
        np.testing.assert_allclose(rods[0][1] - rods[0][0], rods[1][1] - rods[1][0], atol=1e-12)
        np.testing.assert_allclose((rods[0][0] + rods[1][0]) / 2, b[i], atol=1e-12)
        np.testing.assert_allclose((rods[0][1] + rods[1][1]) / 2, c[i], atol=1e-12)
        assert np.linalg.norm(rods[0][0] - rods[1][0]) > 0.02  # drawn as two visible rods
    p, phi = np.asarray(pose[:3]), pose[3]
    rx = np.array([[1, 0, 0], [0, np.cos(phi), -np.sin(phi)], [0, np.sin(phi), np.cos(phi)]])
    for k, arm in enumerate((0, 2)):
        crank = lines[f"crank-{k + 1}"]
        np.testing.assert_allclose(crank[0], p, atol=1e-12)
        np.testing.assert_allclose(crank[1], p + rx @ np.asarray(g.crank)[arm], atol=1e-12)
        np.testing.assert_allclose(crank[1], sub[arm], atol=1e-12)
    tool = lines["tool"]
    np.testing.assert_allclose(tool[1], p + rx @ np.asarray(g.tool), atol=1e-12)
    shaft = lines["shaft"]
    assert np.allclose(shaft[:, 1:], p[1:]) and shaft[1, 0] > p[0] > shaft[0, 0]  # along x
    polys = {c.get_gid() for c in ax.collections}
    assert {"sub-platform-1", "sub-platform-2", "base-plate"} <= polys


def test_update_robot_moves_every_part(params):
    ax = draw_robot(params, POSES[0], labels=False, legend=False)
    update_robot(ax, params, POSES[2])
    lines = drawn_lines(ax)
    g = robot_geometry(params, POSES[2])
    for i in range(4):
        np.testing.assert_allclose(lines[f"proximal-{i + 1}"][1], g["elbow"][i], atol=1e-12)
        for j in (1, 2):
            rod = lines[f"rod-{i + 1}-{j}"]
            assert np.linalg.norm(rod[1] - rod[0]) == pytest.approx(
                float(params.geometry.distal_length), abs=1e-12)


def test_zoomed_lines_keep_their_true_ends(params):
    ax = draw_robot(params, POSES[0], zoom=0.14, legend=False, title=False)
    ln = next(ln for ln in ax.lines if ln.get_gid() == "rod-1-1")
    ends = ln.ends
    assert np.linalg.norm(ends[1] - ends[0]) == pytest.approx(float(params.geometry.distal_length))


def test_unreachable_pose_is_a_value_error(params):
    with pytest.raises(ValueError, match="unreachable"):
        robot_geometry(params, (0.0, 0.0, -0.1, 0.0))


def test_robot_figure_is_a_figure_and_keeps_the_backend(params):
    backend = matplotlib.get_backend()
    fig = robot_figure(params, POSES[0])
    assert isinstance(fig, Figure)
    assert [ax.name for ax in fig.axes] == ["3d", "3d"]  # the whole robot and the zoom
    assert matplotlib.get_backend() == backend


def test_unreachable_pose_leaves_the_previous_file(params, tmp_path):
    out = tmp_path / "robot.png"
    out.write_bytes(b"previous")
    with pytest.raises(ValueError, match="unreachable"):
        draw_robot_file(params, (0.0, 0.0, -0.1, 0.0), out)
    assert out.read_bytes() == b"previous"


def test_draw_command_writes_a_png(tmp_path, capsys):
    out = tmp_path / "robot.png"
    assert main(["draw", "--pose", "0.1", "-0.1", "-0.4", "0.1", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert str(out) in capsys.readouterr().out


def test_draw_command_unreachable_pose_exits_2(tmp_path, capsys):
    out = tmp_path / "robot.png"
    assert main(["draw", "--pose", "0", "0", "-0.1", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "ragnar draw: error:" in err and "unreachable" in err and "arm 1" in err
    assert not out.exists()
