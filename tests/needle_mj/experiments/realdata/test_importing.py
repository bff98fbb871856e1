"""`needle-mj import` (emerson-mat, ndi-csv) and `needle-mj subset`: round trips on synthetic
files written here (mirroring the verified layouts), every bad-file case, subsets."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from needle_mj.dataset import read_dataset, shard_name
from needle_mj.experiments.realdata.importing import (
    QUAT_NORM_TOL,
    ImportFormatError,
    dataset_fingerprint,
    import_recordings,
    read_ndi_tracker,
    write_subset,
)
from needle_mj.experiments.realdata.split import holdout_split
from needle_mj.geometry import from_swing_twist, mat_to_quat, quat_to_mat, so3_exp
from tests.cli import assert_refused, invoke
from tests.needle_mj.helpers import lock_held_by_another_process

DT = 0.025


# ------------------------------------------------------------------------------ emerson-mat
def emerson_truth(n: int = 160, seed: int = 1) -> dict[str, np.ndarray]:
    """A known insertion in the relative frame: heading, roll over several turns, positions."""
    k = np.arange(n)
    a = 3.0 * np.sin(k / 20.0) + 0.15 * k          # α − α0 (rad): reversals and > 3 turns
    theta = 0.8 * a - 0.4 * np.sin(k / 7.0) * (k > 0)  # θ0 = 0: the relative frame starts at identity
    phi = 0.002 * k                               # bend away from e_z
    psi = 0.3 + 0.01 * k
    eta = np.stack([np.sin(phi) * np.cos(psi), np.sin(phi) * np.sin(psi), np.cos(phi)], 1)
    R = from_swing_twist(eta, theta)
    L_mm = 0.13 * k
    p_mm = np.stack([0.5 * np.sin(k / 30.0), -0.02 * k, 0.95 * L_mm], 1)
    p_mm[0] = 0.0
    q = mat_to_quat(R)
    q[5::7] *= -1.0                               # the same rotation, other sign: must not matter
    return {"a": a, "theta": theta, "eta": eta, "R": R, "L_mm": L_mm, "p_mm": p_mm, "q": q,
            "des_mm": np.array([1.0, -2.5, 19.0])}


def write_emerson(path: Path, elements: list[dict | None], drop_field: str | None = None, name: str = "pts1to60") -> None:
    """A MATLAB v7.3-like file: struct array `name` (N×1) whose fields hold object references
    into /#refs#, arrays stored transposed ((N, 2), (N, 7), (1, 3)), empty elements as a (2,)
    uint64 dataset with MATLAB_empty = 1, act(2,:) starting at π — as in pts1to60_v2.mat."""
    with h5py.File(path, "w") as f:
        refs = f.create_group("#refs#")
        g = f.create_group(name)
        g.attrs["MATLAB_class"] = np.bytes_("struct")
        fields = [x for x in ("pose_n", "act", "des_n", "pose") if x != drop_field]
        cols = {fld: [] for fld in fields}
        for e, el in enumerate(elements):
            for fld in fields:
                key = f"{fld}_{e}"
                if el is None:
                    ds = refs.create_dataset(key, data=np.zeros(2, np.uint64))
                    ds.attrs["MATLAB_empty"] = np.uint8(1)
                else:
                    ds = refs.create_dataset(key, data=el[fld])
                ds.attrs["MATLAB_class"] = np.bytes_("double")
                cols[fld].append(ds.ref)
        for fld in fields:
            d = g.create_dataset(fld, (len(elements), 1), dtype=h5py.ref_dtype)
            for e, r in enumerate(cols[fld]):
                d[e, 0] = r


def emerson_element(tr: dict) -> dict:
    act = np.stack([tr["L_mm"], math.pi + tr["a"]], 1)
    pose_n = np.concatenate([tr["p_mm"], tr["q"]], 1)
    return {"act": act, "pose_n": pose_n, "des_n": tr["des_mm"][None, :], "pose": pose_n + 0.0}


def test_emerson_round_trip_recovers_pose_roll_alpha_exactly(tmp_path):
    tr0, tr1 = emerson_truth(160), emerson_truth(90)
    src = tmp_path / "rec.mat"
    write_emerson(src, [emerson_element(tr0), None, emerson_element(tr1)])
    rep = import_recordings("emerson-mat", [src], tmp_path / "ds")
    assert rep.n_insertions == 2 and rep.n_written == 2
    assert [s["element"] for s in rep.skipped_sources] == [2]
    ds = read_dataset(tmp_path / "ds")
    assert ds.manifest["rate_hz"] == 40.0 and ds.manifest["seed"] is None
    assert ds.manifest["source"]["format"] == "emerson-mat"
    assert [int(i) for i in ds.insertion_ids] == [0, 2]  # element index: ids survive skipping
    for cols, tr in zip(ds.insertions(), (tr0, tr1)):
        n = len(tr["a"])
        np.testing.assert_allclose(cols["t"], np.arange(n) * DT, atol=1e-12)
        np.testing.assert_allclose(cols["alpha"], tr["a"], atol=1e-12)
        np.testing.assert_allclose(cols["roll"], tr["theta"], atol=1e-9)
        np.testing.assert_allclose(cols["insert_len"], tr["L_mm"] / 1e3, atol=1e-15)
        pos = np.stack([cols[f"tip_pos_{a}"] for a in "xyz"], 1)
        np.testing.assert_allclose(pos, tr["p_mm"] / 1e3, atol=1e-12)
        np.testing.assert_allclose(np.stack([cols[f"sensor_pos_{a}"] for a in "xyz"], 1), pos, atol=0)
        np.testing.assert_allclose(np.stack([cols[f"sensor_axis_{a}"] for a in "xyz"], 1), tr["eta"], atol=1e-12)
        R = quat_to_mat(np.stack([cols[f"tip_quat_{a}"] for a in "wxyz"], 1))
        np.testing.assert_allclose(R, tr["R"], atol=1e-12)
        R6 = quat_to_mat(np.stack([cols[f"sensor6_quat_{a}"] for a in "wxyz"], 1))
        np.testing.assert_allclose(R6, tr["R"], atol=1e-12)
        np.testing.assert_allclose(cols["target_x"], tr["des_mm"][0] / 1e3)
        np.testing.assert_allclose(cols["target_z"], tr["des_mm"][2] / 1e3)
        # commanded inputs: forward differences that integrate back to the encoder signals
        np.testing.assert_allclose(np.concatenate([[0.0], np.cumsum(cols["u_roll"][:-1] * DT)]), tr["a"], atol=1e-9)
        np.testing.assert_allclose(cols["u_insert"][:-1], 0.13e-3 / DT, rtol=1e-9)
        assert cols["u_insert"][-1] == 0.0 and cols["sensor_valid"].all()


def test_emerson_ids_continue_across_files_and_name_the_element(tmp_path):
    a, b = tmp_path / "a.mat", tmp_path / "b.mat"
    write_emerson(a, [emerson_element(emerson_truth(40)), None, emerson_element(emerson_truth(41))])
    write_emerson(b, [None, emerson_element(emerson_truth(42))], name="second_batch")  # any struct name
    rep = import_recordings("emerson-mat", [a, b], tmp_path / "ds")
    ds = read_dataset(tmp_path / "ds")
    assert [int(i) for i in ds.insertion_ids] == [0, 2, 4]  # b's elements follow a's three
    assert [len(c["t"]) for c in ds.insertions()] == [40, 41, 42]
    assert [(s["file"], s["element"], s["insertion"]) for s in rep.skipped_sources] == [("a.mat", 2, 1), ("b.mat", 1, 3)]
    assert [f["name"] for f in ds.manifest["source"]["files"]] == ["a.mat", "b.mat"]
    with pytest.raises(ImportFormatError, match="holds a different dataset"):  # another order is another import
        import_recordings("emerson-mat", [b, a], tmp_path / "ds")


def test_emerson_oracle_scores_zero_and_rigid_scores_the_known_lag(tmp_path):
    from estimation.registry import make_estimator
    from estimation.training import insertion_list, score_estimator

    tr = emerson_truth(120)
    src = tmp_path / "rec.mat"
    write_emerson(src, [emerson_element(tr)])
    import_recordings("emerson-mat", [src], tmp_path / "ds")
    ins = insertion_list(read_dataset(tmp_path / "ds"))
    assert score_estimator(make_estimator("oracle"), ins).rmse < 1e-9
    rigid = score_estimator(make_estimator("rigid"), ins).rmse
    # score's RMSE: over time steps and the two components of (sin, cos), here θ̃ = α
    d = np.stack([np.sin(tr["a"]) - np.sin(tr["theta"]), np.cos(tr["a"]) - np.cos(tr["theta"])], 1)
    assert rigid == pytest.approx(math.sqrt(np.mean(d**2)), rel=1e-9)


def _bad_emerson(tmp_path, mutate=None, drop_field=None):
    el = emerson_element(emerson_truth(60))
    if mutate:
        mutate(el)
    src = tmp_path / "bad.mat"
    write_emerson(src, [el], drop_field=drop_field)
    return src


def _nan_row(el):
    el["pose_n"][17, 2] = np.nan


def _non_unit(el):
    el["pose_n"][9, 3:] *= 1.0 + 5 * QUAT_NORM_TOL


def _act_wrong_shape(el):
    el["act"] = np.concatenate([el["act"], el["act"][:, :1]], 1)


def _act_in_metres(el):
    el["act"][:, 0] /= 1e3


def _short_act(el):
    el["act"] = el["act"][:-3]


@pytest.mark.parametrize(
    "mutate, drop, fragment",
    [
        (None, "des_n", "lacks field 'des_n'"),
        (_nan_row, None, "pose_n has a NaN or infinite value at sample 18"),
        (_non_unit, None, "quaternion at sample 10 has norm"),
        (_act_wrong_shape, None, "act has shape 3×60"),
        (_act_in_metres, None, "check the units"),
        (_short_act, None, "act has 57 samples but pose_n has 60"),
    ],
)
def test_emerson_bad_files_are_refused_naming_file_and_field(tmp_path, mutate, drop, fragment):
    src = _bad_emerson(tmp_path, mutate, drop)
    out = tmp_path / "ds"
    with pytest.raises(ImportFormatError, match="bad.mat") as err:
        import_recordings("emerson-mat", [src], out)
    assert fragment in str(err.value) and "\n" not in str(err.value)
    assert not out.exists()  # nothing half-written


def test_not_hdf5_and_unknown_format_are_refused(tmp_path):
    src = tmp_path / "x.mat"
    src.write_text("MATLAB 5.0 MAT-file, not v7.3")
    with pytest.raises(ImportFormatError, match="not a MATLAB v7.3"):
        import_recordings("emerson-mat", [src], tmp_path / "ds")
    with pytest.raises(ImportFormatError, match="unknown format"):
        import_recordings("vicon", [src], tmp_path / "ds")


def _ref_to_a_group(f):
    f["pts1to60"]["act"][0, 0] = f["#refs#"].create_group("g").ref


def _compound(f):
    ds = f["#refs#"].create_dataset("c", data=np.zeros(60, np.dtype([("a", float), ("b", float)])))
    f["pts1to60"]["act"][0, 0] = ds.ref


def _external_link(f):
    del f["pts1to60"]["des_n"]
    f["pts1to60"]["des_n"] = h5py.ExternalLink("elsewhere.mat", "/des_n")


def _strings(f):
    f["pts1to60"]["act"][0, 0] = f["#refs#"].create_dataset("s", data=np.array([b"1.5"] * 120).reshape(60, 2)).ref


def _null_reference(f):
    f["pts1to60"]["act"][0, 0] = h5py.Reference()


def _field_is_a_group(f):
    del f["pts1to60"]["pose_n"]
    f["pts1to60"].create_group("pose_n")


@pytest.mark.parametrize("mutate, fragment", [  # issue 24 (10, 18): TypeError, KeyError or a line without the file
    (_ref_to_a_group, "{src} element 1 of pts1to60: field 'act' references a group, not an array"),
    (_compound, "{src} element 1 of pts1to60: field 'act' holds compound data (fields a, b), not numbers"),
    (_external_link, "{src}: field 'des_n' is an external link (to elsewhere.mat:/des_n)"),
    (_strings, "{src} element 1 of pts1to60: field 'act' holds string data, not numbers"),
    (_null_reference, "{src} element 1 of pts1to60: field 'act' holds a null reference"),
    (_field_is_a_group, "{src}: field 'pose_n' is a group, not a struct-array field of references"),
])
def test_cli_emerson_hdf5_that_is_no_matlab_struct_is_one_line_naming_file_and_field(tmp_path, mutate, fragment):
    src = _bad_emerson(tmp_path)
    with h5py.File(src, "a") as f:
        mutate(f)
    out = tmp_path / "ds"
    assert_refused(invoke("import", "emerson-mat", str(src), "--out", str(out)), fragment.format(src=src))
    assert not out.exists()


def test_cli_a_directory_as_source_is_named_a_directory(tmp_path):
    """Issue 24 (20): it said "source file not found"."""
    out = tmp_path / "ds"
    assert_refused(invoke("import", "emerson-mat", str(tmp_path), "--out", str(out)), f"source {tmp_path} is a directory, not a file")
    assert not out.exists()


# ------------------------------------------------------------------------------ ndi-csv
W_ROT = so3_exp(np.array([0.4, -1.1, 0.7]))   # the tracker's frame against the insertion frame
W_POS_MM = np.array([-3.0, -31.0, -71.0])
V_MM_S = W_ROT @ np.array([0.0, 0.0, 5.0])    # straight insertion at 5 mm/s along the first heading
OMEGA = 3.0                                   # rad/s about the needle axis: several turns


def tracker_pose(t: np.ndarray, t0: float, axis=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Tracker-frame pose: constant velocity, constant angular velocity about a body-fixed
    axis, so that linear interpolation and slerp are exact."""
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    R = W_ROT @ so3_exp(OMEGA * (t - t0)[:, None] * u)
    p = W_POS_MM + (t - t0)[:, None] * V_MM_S
    return p, R


def write_tracker(path: Path, t: np.ndarray, p: np.ndarray, R: np.ndarray, missing=(), style="capi",
                  edit=None) -> None:
    q = mat_to_quat(R)
    if style == "capi":  # the CAPI sample's header with timespec columns added, as copies of it that log time do
        head = "#Tools,ToolInfo,Frame#,PortHandle,Face#,timespec_s,timespec_ns,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,#Markers"
    else:                # a made-up frame-numbered two-tool header (no NDI Track CSV layout is published)
        head = "Tools,Port 1,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Port 2,Frame,Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error"
    lines = [head]
    for i, ti in enumerate(t):
        miss = i in missing
        pose = ["", "", "", "", "", "", ""] if miss else [f"{x:.17g}" for x in (*q[i], *p[i])]
        state = "Missing" if miss else "OK"
        if style == "capi":
            s, ns = int(ti // 1), round((ti - ti // 1) * 1e9)
            lines.append(",".join(["1", "tip s/n:1", str(i), "Port:1", "0", str(s), str(ns), state, *pose, "0.12", "0"]))
        else:
            other = ["Port 2", str(i), "0", "OK", "1", "0", "0", "0", "9", "9", "9", "0.1"]
            lines.append(",".join(["2", "Port 1", str(i), "0", state, *pose, "0.12", *other]))
    if edit:
        lines = edit(lines)
    path.write_text("\n".join(lines) + "\n")


def write_actuator(path: Path, t: np.ndarray, ins_mm: np.ndarray, roll_rad: np.ndarray, header="time_s,insertion_mm,roll_rad",
                   scale_ins=1.0, scale_roll=1.0) -> None:
    rows = [header] + [f"{a:.17g},{b * scale_ins:.17g},{c * scale_roll:.17g}" for a, b, c in zip(t, ins_mm, roll_rad)]
    path.write_text("\n".join(rows) + "\n")


def ndi_files(tmp_path: Path, name="a", style="capi", missing=(), axis=(0.0, 0.0, 1.0), act_header="time_s,insertion_mm,roll_rad",
              scale_ins=1.0, scale_roll=1.0, edit=None):
    t_tr = 0.0123 + np.arange(321) / 40.0     # 40 Hz tracker, phase-shifted against the control clock
    p, R = tracker_pose(t_tr, t_tr[0], axis)
    t_act = -0.5 + np.arange(840) / 100.0     # 100 Hz actuator log, longer on the left
    ins = 10.0 + 5.0 * t_act
    roll = 2.0 + 1.7 * t_act
    tracker, act = tmp_path / f"{name}_tip.csv", tmp_path / f"{name}_act.csv"
    write_tracker(tracker, t_tr, p, R, missing, style, edit)
    write_actuator(act, t_act, ins, roll, act_header, scale_ins, scale_roll)
    return tracker, act, t_tr, t_act


def test_ndi_round_trip_resamples_onto_the_control_clock_exactly(tmp_path):
    tracker, act, t_tr, t_act = ndi_files(tmp_path, missing=(100, 101, 102))
    import_recordings("ndi-csv", [tracker, act], tmp_path / "ds")
    ds = read_dataset(tmp_path / "ds")
    cols = next(ds.insertions())
    t0, t1 = t_tr[0], min(t_tr[-1], t_act[-1])
    tk = t0 + np.arange(int(math.floor((t1 - t0) * 40.0 + 1e-9)) + 1) / 40.0
    assert len(cols["t"]) == len(tk)
    np.testing.assert_allclose(cols["t"], tk - t0, atol=1e-12)
    # relative to the first tip pose: straight along +z at 5 mm/s, rolling at OMEGA about the axis
    np.testing.assert_allclose(cols["tip_pos_z"], 5e-3 * (tk - t0), atol=1e-9)
    np.testing.assert_allclose(cols["tip_pos_x"], 0.0, atol=1e-9)
    np.testing.assert_allclose(cols["roll"], OMEGA * (tk - t0), atol=1e-7)
    assert cols["roll"][-1] > 4 * math.pi      # unwrapped through several turns
    np.testing.assert_allclose(cols["sensor_axis_z"], 1.0, atol=1e-12)
    np.testing.assert_allclose(cols["alpha"], 1.7 * (tk - t0), atol=1e-9)
    np.testing.assert_allclose(cols["insert_len"], (10.0 + 5.0 * tk) / 1e3, atol=1e-12)
    np.testing.assert_allclose(cols["target_z"], 5e-3 * (tk[-1] - t0), atol=1e-9)  # final tip position
    # three missing 40 Hz frames: the control samples more than a period from any valid frame are dropouts
    valid_t = np.delete(t_tr, [100, 101, 102])
    dist = np.min(np.abs(tk[:, None] - valid_t[None, :]), 1)
    np.testing.assert_array_equal(cols["sensor_valid"], dist <= 0.025 + 1e-9)
    assert (~cols["sensor_valid"]).sum() >= 1


def test_ndi_track_export_with_frames_and_a_tilted_rotation(tmp_path):
    axis = (0.3, -0.2, 1.0)
    tracker, act, t_tr, _ = ndi_files(tmp_path, style="track", axis=axis)
    # NDI Track has frame numbers only; Frame 0 is at t = 0 on the log's clock
    import_recordings("ndi-csv", [tracker, act], tmp_path / "ds", frame_rate_hz=40.0)
    cols = next(read_dataset(tmp_path / "ds").insertions())
    t0 = 0.0
    tk = t0 + np.arange(len(cols["t"])) / 40.0
    u = np.asarray(axis) / np.linalg.norm(axis)
    R_expected = so3_exp(OMEGA * tk[:, None] * u)   # R0ᵀR(t): slerp of a one-axis rotation is exact
    R = quat_to_mat(np.stack([cols[f"tip_quat_{a}"] for a in "wxyz"], 1))
    np.testing.assert_allclose(R, R_expected, atol=1e-9)
    np.testing.assert_allclose(cols["tip_pos_z"], 5e-3 * tk, atol=1e-9)
    assert len(cols["t"]) == 316  # overlap of frames 0..320 (0–8 s) and the log (to 7.89 s): 0–7.875 s


# The two published NDI layouts, written exactly as their writers do (the importer's docstring
# cites both). Values are formatted as the writers format them: the CAPI sample streams doubles
# with std::setprecision(6), i.e. printf's %.6g; the Aurora export shows 4 decimals for the
# quaternion and 2 for the position (mm).
CAPI_TOOL_COLUMNS = "ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,#Markers"


def capi_tool_fields(info: str, frame: int, handle: int, q, p, missing: bool, markers=()) -> list[str]:
    """One tool's fields of a CAPIsample row (main.cpp: toolInfo, then toolDataToCSV)."""
    g = lambda v: f"{v:.6g}"  # noqa: E731
    pose = ["Missing", *[""] * 8] if missing else ["Enabled", *map(g, q), *map(g, p), g(0.0821)]
    out = [info, str(frame), f"Port:{handle}", "0", *pose, str(len(markers))]
    for m in markers:  # each marker: status,tx,ty,tz (blank position when Missing)
        out += ["Missing", "", "", ""] if m is None else ["OK", *map(g, m)]
    return out


def write_capi_sample_csv(path: Path, frames: np.ndarray, tools: list[dict]) -> None:
    """CAPIsample's writeCSV: "#Tools", a block of columns per tool (markers after it), then one
    row per line written: the tool count and each tool's fields. std::endl ends each line."""
    head = "#Tools" + "".join(
        "," + CAPI_TOOL_COLUMNS + "".join(f",Marker{m}.Status,Tx,Ty,Tz" for m in range(tool["n_markers"])) for tool in tools)
    lines = [head]
    for i, f in enumerate(frames):
        row = [str(len(tools))]
        for tool in tools:
            markers = [None if (i, m) in tool.get("missing_markers", ()) else tool["p"][i] + 50.0 * m
                       for m in range(tool["n_markers"])]
            row += capi_tool_fields(tool["info"], int(f), tool["handle"], tool["q"][i], tool["p"][i],
                                    i in tool.get("missing", ()), markers)
        lines.append(",".join(row))
    path.write_text("\n".join(lines) + "\n")


def write_aurora_port_export(path: Path, frames: np.ndarray, q: np.ndarray, p: np.ndarray) -> None:
    """The NDI Aurora per-port file as HAS-Motion's "Importing Aurora Files" shows it: the
    "Collection Data" line, blank lines, `Frame, Q0, Qx, Qy, Qz, x, y, z,`, rows ending in ","."""
    lines = ["Collection Data : Port 01 ( Traxtal Tech S/N: 343BBC0E Type: 01000000 Rev: 000 ) [August 17, 2002 02:16AM]",
             "", "", "Frame, Q0, Qx, Qy, Qz, x, y, z,"]
    for f, qi, pi in zip(frames, q, p):
        lines.append(", ".join([str(int(f)), *(f"{v:.4f}" for v in qi), *(f"{v:.2f}" for v in pi)]) + ",")
    path.write_text("\n".join(lines) + "\n")


def imported_against_truth(tmp_path: Path, tracker: Path, frames: np.ndarray, rate_hz: float, missing=(),
                           atol_rad: float = 1e-5, atol_m: float = 1e-6) -> dict[str, np.ndarray]:
    """Import (tracker, a matching actuator log) through the command line and check every
    control sample's pose against the truth `tracker_pose` the file was written from."""
    t_tr = frames / rate_hz
    t_act = t_tr[0] - 0.3 + np.arange(int((t_tr[-1] - t_tr[0] + 0.2) * 100)) / 100.0  # 100 Hz, same clock
    act = tmp_path / "act.csv"
    write_actuator(act, t_act, 10.0 + 5.0 * (t_act - t_tr[0]), 1.7 * (t_act - t_tr[0]))
    res = invoke("import", "ndi-csv", str(tracker), str(act), "--out", str(tmp_path / "ds"), "--frame-rate-hz", repr(rate_hz))
    assert res.returncode == 0, res.stderr
    cols = next(read_dataset(tmp_path / "ds").insertions())
    t0, t1 = t_tr[0], min(t_tr[-1], t_act[-1])
    tk = t0 + np.arange(int(math.floor((t1 - t0) * 40.0 + 1e-9)) + 1) / 40.0
    assert len(cols["t"]) == len(tk)
    # the pose relative to the first tip pose (the file's first frame): along +z at 5 mm/s,
    # rolling at OMEGA about the needle axis (slerp and linear interpolation are exact for it)
    R = quat_to_mat(np.stack([cols[f"tip_quat_{a}"] for a in "wxyz"], 1))
    np.testing.assert_allclose(R, so3_exp(OMEGA * (tk - t0)[:, None] * np.array([0.0, 0.0, 1.0])), atol=atol_rad)
    np.testing.assert_allclose(np.stack([cols[f"tip_pos_{a}"] for a in "xyz"], 1),
                               np.stack([0 * tk, 0 * tk, 5e-3 * (tk - t0)], 1), atol=atol_m)
    np.testing.assert_allclose(cols["roll"], OMEGA * (tk - t0), atol=atol_rad)
    np.testing.assert_allclose(cols["alpha"], 1.7 * (tk - t0), atol=1e-9)
    valid_t = np.delete(t_tr, list(missing))
    dist = np.min(np.abs(tk[:, None] - valid_t[None, :]), 1)
    np.testing.assert_array_equal(cols["sensor_valid"], dist <= 0.025 + 1e-9)
    return cols


@pytest.mark.parametrize("system", ["aurora", "polaris"])
def test_ndi_capi_sample_csv_is_read_as_ndi_writes_it(tmp_path, system):
    """Two tools (the needle's first): Aurora EM tools carry no markers, Polaris passive tools
    four each, so marker Tx,Ty,Tz columns follow the tool's own. Frame numbers are the
    tracker's (large, with a skipped frame: the BX loop writes only new frames); a run of
    Missing frames of the needle's tool is a dropout."""
    # the frame counter's rate: 40 Hz for an Aurora (its default update rate); 60 Hz as NDI's API guide
    # gives it (quoted in scikit-surgerynditracker's get_frame)
    rate = 40.0 if system == "aurora" else 60.0
    frames = 418_220 + np.concatenate([np.arange(0, 200), np.arange(201, 420)])
    p, R = tracker_pose(frames / rate, frames[0] / rate)
    q = mat_to_quat(R)
    p2, R2 = tracker_pose(frames / rate, 0.0, axis=(1.0, 0.0, 0.0))  # another tool moving otherwise
    n_markers = 0 if system == "aurora" else 4
    missing = set(range(150, 156))
    tools = [dict(info="610066 s/n:3A2B0C01", handle=10, q=q, p=p, n_markers=n_markers, missing=missing,
                  missing_markers={(3, 1)}),
             dict(info="610066 s/n:3A2B0C02", handle=11, q=mat_to_quat(R2), p=p2 + 40.0, n_markers=n_markers,
                  missing={7})]
    tracker = tmp_path / "capi.csv"
    write_capi_sample_csv(tracker, frames, tools)
    lines = tracker.read_text().splitlines()
    assert lines[0].startswith("#Tools,ToolInfo,Frame#,PortHandle,Face#,TransformStatus,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,#Markers")
    assert lines[1 + 150].split(",")[5:15] == ["Missing", *[""] * 8, str(n_markers)]
    # 6 significant digits: the quaternion within ~1e-6, the position (tens of mm) within 1e-7 m
    imported_against_truth(tmp_path, tracker, frames, rate, missing=missing, atol_rad=2e-5, atol_m=2e-7)


def test_ndi_aurora_port_export_is_read_as_published(tmp_path):
    """The "Collection Data" line and blank lines above the header, x,y,z for the position,
    a trailing comma; frames 32 counts apart read at 1000 Hz as Visual3D's example reads them."""
    frames = 1_369_560 + 32 * np.arange(300)
    p, R = tracker_pose(frames / 1000.0, frames[0] / 1000.0)
    tracker = tmp_path / "port01.txt"
    write_aurora_port_export(tracker, frames, mat_to_quat(R), p)
    assert tracker.read_text().splitlines()[3] == "Frame, Q0, Qx, Qy, Qz, x, y, z,"
    # 4 decimals of the quaternion, 0.01 mm of the position
    imported_against_truth(tmp_path, tracker, frames, 1000.0, atol_rad=5e-4, atol_m=1e-5)
    # an error's row counts the lines above the header too (non-blank rows, as everywhere in
    # ndi-csv: the "Collection Data" line is row 1, the header row 2): file line 11 is row 9
    bad = tracker.read_text().splitlines()
    bad[10] = bad[10].replace(", ", ", x", 1)
    tracker.write_text("\n".join(bad) + "\n")
    with pytest.raises(ImportFormatError, match=r"port01.txt: row 9, column Q0: 'x"):
        read_ndi_tracker(tracker, frame_rate_hz=1000.0)


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"edit": lambda ls: [ls[0].replace(",Tz,", ",Tq,")] + ls[1:]}, "missing column Tz"),
        ({"edit": lambda ls: ls[:51] + [ls[52], ls[51]] + ls[53:]}, "time is not increasing at row 53"),
        ({"edit": lambda ls: ls[:20] + [_nan_pose(ls[20])] + ls[21:]}, "row 21 has a blank or NaN pose"),
        ({"edit": lambda ls: ls[:30] + [_scale_quat(ls[30], 1.01)] + ls[31:]}, "quaternion at row 31 has norm"),
        ({"act_header": "time_s,insertion_cm,roll_rad"}, "need exactly one of insertion_mm, insertion_m (found insertion_cm)"),
        ({"act_header": "time_s,insertion_m,roll_rad"}, "insertion length reaches"),
        ({"act_header": "time_s,insertion_mm,roll_rad", "scale_ins": 1e-3}, "check the units"),
        ({"act_header": "t,insertion_mm,roll_rad"}, "missing column time_s"),
    ],
)
def test_ndi_bad_files_are_refused_naming_file_and_row(tmp_path, kwargs, fragment):
    tracker, act, _, _ = ndi_files(tmp_path, **kwargs)
    with pytest.raises(ImportFormatError) as err:
        import_recordings("ndi-csv", [tracker, act], tmp_path / "ds")
    msg = str(err.value)
    assert fragment in msg and "\n" not in msg and ("a_tip.csv" in msg or "a_act.csv" in msg)
    assert not (tmp_path / "ds").exists()


def test_cli_ndi_csv_field_over_the_csv_limit_names_file_and_line(tmp_path):
    """Issue 24 (9): a field over 131 072 characters raised _csv.Error."""
    huge = lambda ls: ls[:40] + [ls[40].rsplit(",", 1)[0] + "," + "9" * 200_000] + ls[41:]  # noqa: E731
    tracker, act, _, _ = ndi_files(tmp_path, edit=huge)
    out = tmp_path / "ds"
    assert_refused(invoke("import", "ndi-csv", str(tracker), str(act), "--out", str(out)),
                   f"{tracker}: line 41: not a readable CSV row (field larger than field limit")
    assert not out.exists()


def test_ndi_logs_overlapping_for_longer_than_an_insertion_are_refused_before_resampling(tmp_path):
    """A clock in ns read as s asked for terabytes (the overlap sizes the resampled arrays)."""
    tracker, act = tmp_path / "t.csv", tmp_path / "a.csv"
    tracker.write_text("Q0,Qx,Qy,Qz,Tx,Ty,Tz,time_s\n1,0,0,0,0,0,0,0\n1,0,0,0,0,0,50,1e12\n")
    act.write_text("time_s,insertion_mm,roll_rad\n0,0,0\n1e12,50,1\n")
    with pytest.raises(ImportFormatError, match=r"t.csv\+a.csv: the tracker and actuator logs overlap for 1e\+12 s"):
        import_recordings("ndi-csv", [tracker, act], tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


def _nan_pose(line: str) -> str:
    c = line.split(",")
    c[8:15] = ["nan"] * 7  # Q0..Tz of the CAPI-style row, its state still OK
    return ",".join(c)


def _scale_quat(line: str, f: float) -> str:
    c = line.split(",")
    for j in range(8, 12):
        c[j] = repr(float(c[j]) * f)
    return ",".join(c)


def test_ndi_pairs_and_overlap_are_checked(tmp_path):
    tracker, act, _, _ = ndi_files(tmp_path)
    with pytest.raises(ImportFormatError, match="pairs TRACKER.csv ACTUATOR.csv; got 3 files"):
        import_recordings("ndi-csv", [tracker, act, tracker], tmp_path / "ds")
    late = tmp_path / "late_act.csv"
    write_actuator(late, 100.0 + np.arange(10) / 100.0, np.arange(10.0), np.zeros(10))
    with pytest.raises(ImportFormatError, match="overlap for less than one control period"):
        import_recordings("ndi-csv", [tracker, late], tmp_path / "ds")
    with pytest.raises(ImportFormatError, match="no time column"):
        t2, a2, _, _ = ndi_files(tmp_path, name="b", style="track")
        import_recordings("ndi-csv", [t2, a2], tmp_path / "ds")


# ------------------------------------------------------------------------------ output handling
def test_resume_is_exact_and_a_different_import_is_refused_untouched(tmp_path):
    a = tmp_path / "a.mat"
    write_emerson(a, [emerson_element(emerson_truth(50)), emerson_element(emerson_truth(70))])
    out = tmp_path / "ds"
    import_recordings("emerson-mat", [a], out)
    before = {p.name: p.read_bytes() for p in sorted((out / "data").iterdir())} | {"m": (out / "manifest.json").read_bytes()}
    (out / "data" / shard_name(1)).unlink()
    rep = import_recordings("emerson-mat", [a], out)
    assert (rep.n_written, rep.n_skipped_existing) == (1, 1)
    again = import_recordings("emerson-mat", [a], out)  # now a no-op
    assert (again.n_written, again.n_skipped_existing) == (0, 2)
    after = {p.name: p.read_bytes() for p in sorted((out / "data").iterdir())} | {"m": (out / "manifest.json").read_bytes()}
    assert after == before
    b = tmp_path / "b.mat"
    write_emerson(b, [emerson_element(emerson_truth(55))])
    with pytest.raises(ImportFormatError, match="holds a different dataset"):
        import_recordings("emerson-mat", [b], out)
    assert {p.name: p.read_bytes() for p in sorted((out / "data").iterdir())} | {"m": (out / "manifest.json").read_bytes()} == before
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    with pytest.raises(ImportFormatError, match="holds no dataset manifest"):
        import_recordings("emerson-mat", [a], junk)
    assert sorted(p.name for p in junk.iterdir()) == ["notes.txt"]


def test_cli_import_and_subset_one_line_errors(tmp_path):
    src = _bad_emerson(tmp_path, _non_unit)
    res = invoke("import", "emerson-mat", str(src), "--out", str(tmp_path / "ds"))
    assert res.returncode == 2
    assert_refused(res, "not unit")
    good = tmp_path / "good.mat"
    write_emerson(good, [emerson_element(emerson_truth(40)) for _ in range(4)])
    res = invoke("import", "emerson-mat", str(good), "--out", str(tmp_path / "ds"))
    assert res.returncode == 0, res.stderr
    res = invoke("subset", str(tmp_path / "ds"), "--part", "fit", "--holdout", "0.5", "--seed", "3", "--out", str(tmp_path / "fit"))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "fit" / "manifest.json").read_text())["subset"]["insertions"] == holdout_split(range(4), 3, 0.5)[0]
    res = invoke("subset", str(tmp_path / "ds"), "--part", "both", "--out", str(tmp_path / "x"))
    assert res.returncode == 2
    assert_refused(res, "--part must be fit or heldout")


# ------------------------------------------------------------------------------ subsets
def test_subsets_are_disjoint_deterministic_and_readable(tmp_path):
    src = tmp_path / "rec.mat"
    elements = [emerson_element(emerson_truth(30 + 3 * k)) for k in range(10)]
    elements[4] = None
    write_emerson(src, elements)
    ds_dir = tmp_path / "ds"
    import_recordings("emerson-mat", [src], ds_dir)
    ids = [int(i) for i in read_dataset(ds_dir).insertion_ids]
    fit_ids, held_ids = holdout_split(ids, seed=0, fraction=0.3)
    got_fit, _ = write_subset(ds_dir, tmp_path / "fit", part="fit", seed=0, fraction=0.3)
    got_held, _ = write_subset(ds_dir, tmp_path / "held", part="heldout", seed=0, fraction=0.3)
    assert (got_fit, got_held) == (fit_ids, held_ids)
    assert not set(got_fit) & set(got_held) and sorted(got_fit + got_held) == ids
    fit, held = read_dataset(tmp_path / "fit"), read_dataset(tmp_path / "held")
    assert [int(i) for i in fit.insertion_ids] == fit_ids and [int(i) for i in held.insertion_ids] == held_ids
    sub = held.manifest["subset"]
    assert (sub["part"], sub["seed"], sub["fraction"], sub["insertions"]) == ("heldout", 0, 0.3, held_ids)
    assert sub["parent_fingerprint"] == dataset_fingerprint(ds_dir) and sub["parent_n_insertions"] == len(ids)
    assert held.manifest["source"] == read_dataset(ds_dir).manifest["source"]
    for i in held_ids:  # shards are copied byte for byte
        assert (tmp_path / "held" / "data" / shard_name(i)).read_bytes() == (ds_dir / "data" / shard_name(i)).read_bytes()
    # the same request again is a no-op with the same bytes; another split into it is refused
    snapshot = {p.name: p.read_bytes() for p in (tmp_path / "held" / "data").iterdir()}
    assert write_subset(ds_dir, tmp_path / "held", part="heldout", seed=0, fraction=0.3) == (held_ids, 0)
    with pytest.raises(ImportFormatError, match="holds a different dataset"):
        write_subset(ds_dir, tmp_path / "held", part="heldout", seed=1, fraction=0.3)
    assert {p.name: p.read_bytes() for p in (tmp_path / "held" / "data").iterdir()} == snapshot
    # a fresh directory gets the same bytes (determinism)
    write_subset(ds_dir, tmp_path / "held2", part="heldout", seed=0, fraction=0.3)
    assert dataset_fingerprint(tmp_path / "held2") == dataset_fingerprint(tmp_path / "held")


def test_an_output_being_written_elsewhere_is_refused(tmp_path):
    """The lock every dataset writer holds (`needle_mj.io.output_lock`): an import into a
    directory another process is writing fails at once, naming it, and writes nothing."""
    src = tmp_path / "rec.mat"
    write_emerson(src, [emerson_element(emerson_truth(30))])
    out = tmp_path / "ds"
    out.mkdir()
    with lock_held_by_another_process(out) as holder:
        with pytest.raises(ImportFormatError, match=rf"{out} is being written by another needle-mj process \(pid {holder.pid}\)"):
            import_recordings("emerson-mat", [src], out)
        assert not any(out.iterdir())
    assert import_recordings("emerson-mat", [src], out).n_written == 1
    assert sorted(p.name for p in out.iterdir()) == ["data", "manifest.json"]  # the lock lies beside, not inside


# ------------------------------------------------------------------------------ needle-mj
def test_a_simulated_dataset_imports_as_its_recordings_would(tmp_path):
    """`import needle-mj`: the 6-DOF reading becomes the recorded pose, re-expressed relative to
    the first reading exactly as a recording is (closed form), θ is that reading's relative
    roll, the 5-DOF columns are the 6-DOF pose, α and the insertion length are the encoders',
    and the bevel's own pose is gone; with a coil mounted off the bevel the imported roll differs
    from the simulator's by that mount only."""
    from needle_mj.config import SensorParams
    from needle_mj.experiments.realdata.importing import import_recordings
    from needle_mj.geometry import relative_roll
    from tests.needle_mj.experiments.realdata.test_replay import make_dataset, small_preset

    sensor = SensorParams(roll_offset_rad=0.584, axis_tilt_rad=(-0.0246, 0.0321), latency_steps=2)
    sim = make_dataset(tmp_path / "sim", small_preset(), 2, sensor=sensor)
    rep = import_recordings("needle-mj", [sim], tmp_path / "rec")
    assert rep.n_insertions == 2 and rep.n_written == 2
    src, rec = read_dataset(sim), read_dataset(tmp_path / "rec")
    assert rec.manifest["source"]["format"] == "needle-mj" and rec.manifest["params"] == {}
    for a, b in zip(src.insertions(), rec.insertions()):
        assert a["insertion"][0] == b["insertion"][0]
        q = np.stack([a[f"sensor6_quat_{k}"] for k in "wxyz"], -1)
        R = quat_to_mat(q)
        p = np.stack([a[f"sensor6_pos_{k}"] for k in "xyz"], -1)
        R_rel = np.einsum("ji,njk->nik", R[0], R)
        np.testing.assert_allclose(quat_to_mat(np.stack([b[f"tip_quat_{k}"] for k in "wxyz"], -1)), R_rel, atol=1e-9)
        np.testing.assert_allclose(np.stack([b[f"tip_pos_{k}"] for k in "xyz"], -1), (p - p[0]) @ R[0], atol=1e-12)
        np.testing.assert_allclose(np.stack([b[f"sensor_pos_{k}"] for k in "xyz"], -1), (p - p[0]) @ R[0], atol=1e-12)
        np.testing.assert_allclose(np.stack([b[f"sensor_axis_{k}"] for k in "xyz"], -1), R_rel[:, :, 2], atol=1e-9)
        np.testing.assert_allclose(b["roll"], relative_roll(q), atol=1e-12)
        np.testing.assert_allclose(b["alpha"], a["alpha"] - a["alpha"][0], atol=1e-15)
        np.testing.assert_allclose(b["insert_len"], a["insert_len"], atol=1e-15)
        tgt = np.array([a[f"target_{k}"][0] for k in "xyz"])
        np.testing.assert_allclose([b[f"target_{k}"][0] for k in "xyz"], R[0].T @ (tgt - p[0]), atol=1e-12)
        # the recorded roll is the coil's: it starts at 0 where the simulator's bevel roll does
        # too, and follows it 2 periods late (the tracker's latency) within the 6-DOF noise, not
        # 0.584 rad off
        d = np.abs(np.angle(np.exp(1j * (b["roll"][2:] - a["roll"][:-2]))))
        assert abs(b["roll"][0]) < 1e-15 and np.median(d) < 0.05
    # the same request resumes (nothing to write); a recording cannot be imported as a simulation
    assert import_recordings("needle-mj", [sim], tmp_path / "rec").n_written == 0
    with pytest.raises(ImportFormatError, match="not a simulated dataset"):
        import_recordings("needle-mj", [tmp_path / "rec"], tmp_path / "rec2")
    with pytest.raises(ImportFormatError, match="one simulated dataset directory"):
        import_recordings("needle-mj", [sim / "manifest.json"], tmp_path / "rec3")
    assert not (tmp_path / "rec2").exists() and not (tmp_path / "rec3").exists()
