"""The period kernel steps MuJoCo itself (`needle_mj.period.MjRows`, `kernels.period_rows`):
its substeps are the bindings' `mujoco.mj_step`, bit for bit, on the row's own model and data."""

from __future__ import annotations

import copy
import ctypes
import pickle

import mujoco
import numpy as np
import pytest

from needle_mj.period import MJ_CALLBACKS, MjRows, mj_callback_addresses, mj_step_address
from needle_mj.simulator import Simulator


def test_a_periods_mujoco_steps_are_the_bindings_mj_step():
    """Brain has no stick–slip, so a period's friction is constant over its substeps: after the
    period the model holds what the substeps ran with, and the bindings' `mj_step` from the state
    before must give the chain state after, bit for bit (one substep fewer must not)."""
    sim = Simulator("brain")
    sim.reset(seed=3)
    for k in range(30):
        sim.step(0.005, 2.0 if k < 20 else -2.0)
    model, data = sim.model, sim.chain.data
    before = copy.copy(data)
    sim.step(0.005, -2.0)
    fields = ("qpos", "qvel", "act", "qacc_warmstart")
    for nstep, equal in ((sim.numerics.substeps, True), (sim.numerics.substeps - 1, False)):
        replay = copy.copy(before)
        replay.ctrl[:] = data.ctrl
        mujoco.mj_step(copy.copy(model), replay, nstep=nstep)  # the friction the kernel wrote this period
        assert all(np.array_equal(getattr(replay, f), getattr(data, f)) for f in fields) == equal
        assert (replay.time == data.time) == equal


def test_the_rows_point_at_their_own_models_and_data():
    sims = [Simulator("brain") for _ in range(2)]
    rows = MjRows.of_data([s.model for s in sims], [s.chain.data for s in sims])
    for i, s in enumerate(sims):
        assert rows.ptrs[i, 0] == s.model._address and rows.ptrs[i, 1] == s.chain.data._address
        assert rows.ptrs[i, 2] == s.model.dof_frictionloss.ctypes.data
        assert rows.ptrs[i, 6] == s.chain.data.qpos.ctypes.data
    assert rows.ptrs[0, 0] != rows.ptrs[1, 0]
    assert mj_step_address() == mj_step_address() != 0
    with pytest.raises(ValueError, match="share their sizes"):
        MjRows.of_data([sims[0].model, Simulator("gelatin").model], [sims[0].chain.data, sims[1].chain.data])


def test_a_simulator_refuses_to_be_copied_rather_than_step_another_ones_memory():
    """A copy would carry the original's addresses (`MjRows.ptrs`): its periods would write into
    the original's MuJoCo arrays, or freed ones."""
    sim = Simulator("brain")
    sim.reset(seed=0)
    for copier in (copy.deepcopy, pickle.dumps):  # (a shallow copy shares the rows themselves)
        with pytest.raises(TypeError, match="cannot be copied or pickled"):
            copier(sim)


def test_with_a_mujoco_callback_installed_the_bindings_step_and_its_exception_is_raised():
    """MuJoCo's error handler, met inside the kernel's own `mj_step`, would end the process; with a
    callback installed (which may raise) the Simulator steps through the bindings, which raise."""
    def run(sim):
        sim.reset(seed=1)
        return [sim.step(0.005, 2.0 if k < 10 else -2.0) for k in range(20)]

    plain = run(Simulator("gelatin"))
    calls = []
    try:
        mujoco.set_mjcb_control(lambda m, d: calls.append(1))
        observed = run(Simulator("gelatin"))
        assert len(calls) >= 20 * 3  # the callback ran in every substep: MuJoCo went through the bindings
        for a, b in zip(plain, observed):
            assert np.array_equal(a.tip_rotation, b.tip_rotation) and a.roll_rad == b.roll_rad

        def boom(m, d):
            raise RuntimeError("boom")

        mujoco.set_mjcb_control(boom)
        sim = Simulator("brain")
        sim.reset(seed=0)
        with pytest.raises(Exception, match="boom"):
            sim.step(0.005, 1.0)
    finally:
        mujoco.set_mjcb_control(None)


def test_by_default_no_callback_is_set_so_the_kernel_steps_mujoco_itself():
    """The bindings set `mjcb_time` to their own timer; that must not send every period through
    the bindings (which it did, unseen, until this test)."""
    table = mj_callback_addresses()
    assert table.shape == (len(MJ_CALLBACKS), 2) and mj_step_address() != 0
    for addr, allowed in table.tolist():
        assert ctypes.c_int64.from_address(addr).value == allowed
    try:
        mujoco.set_mjcb_control(lambda m, d: None)
        assert any(ctypes.c_int64.from_address(a).value != v for a, v in table.tolist())
    finally:
        mujoco.set_mjcb_control(None)
