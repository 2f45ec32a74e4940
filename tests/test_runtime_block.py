"""The block path through the runtime on the simulated robot (sEMG at the loop rate): the same
code as the one-sample path, bit for bit, and the same as the chain run offline on the record."""
import numpy as np

from ewrehab.hardware.sim import SimFault

from runtime_helpers import DT, replay_chain, run_short


def test_sim_block_path_is_the_one_sample_path_bit_for_bit(tmp_path):
    r, data, s = run_short(tmp_path, **{"session.mode": "active", "calibration.force_model_contractions": 1})
    tk, emg_s, fs = data.streams["tick"], data.streams["emg"], data.streams["force"]
    assert np.all(tk["emg_n"] == 1)  # the sim: one sEMG sample per tick
    rows, fused, offline, n = replay_chain(data, s)
    assert n == s.loop.emg_samples == r.metrics["emg_chain"]["received_in_training"] == len(rows)
    np.testing.assert_array_equal(fused, offline)  # streaming = batch
    assert np.ptp(fused) > 1.0  # the subject pushed: a test that can fail
    # the one-sample path (CompliantLoop.tick, as before the block path) on the same inputs
    emg = np.c_[emg_s["emg_biceps_v"], emg_s["emg_pronator_teres_v"], emg_s["emg_supinator_v"]]
    F = np.c_[fs["f_x_n"], fs["f_y_n"], fs["f_z_n"]]
    q, qd = np.c_[tk["q_elbow_rad"], tk["q_wrist_rad"], tk["q_radioulnar_rad"]], \
        np.c_[tk["qd_elbow_rad_s"], tk["qd_wrist_rad_s"], tk["qd_radioulnar_rad_s"]]
    tau = np.c_[tk["tau_ctrl_elbow_nm"], tk["tau_ctrl_wrist_nm"], tk["tau_ctrl_radioulnar_nm"]]
    loop = s.loop
    loop.reset(s._hold.q)
    for i in rows:
        np.testing.assert_array_equal(loop.tick(emg[i], F[i], q[i], qd[i], DT), tau[i])


def test_sim_emg_gap_is_recorded_force_only_and_the_chain_continues(tmp_path):
    t0, gap = 1.2, 0.1
    r, data, s = run_short(tmp_path, [SimFault("emg_drop", t0, gap)], **{"session.mode": "active"})
    assert r.exit_code == 0 and not r.faults  # the sEMG is not needed for safety: no stop
    tk = data.streams["tick"]
    t, fo = tk["t_s"], tk["force_only"] > 0
    g, = r.metrics["emg_chain"]["gaps"]
    ev = [(e["t_s"], e["detail"]) for e in data.events if e["kind"] == "warning"]
    gap_ev = [x for x in ev if x[1].startswith(("sEMG gap", "sEMG back", "sEMG fusion resumed"))]
    assert [d.split(":")[0].split(" after")[0] for _, d in gap_ev] == ["sEMG gap", "sEMG back", "sEMG fusion resumed"], ev
    assert [x[0] for x in gap_ev] == [g["stale_t_s"], g["back_t_s"], g["fusion_t_s"]]
    assert any("sEMG stale (gap)" in d for _, d in ev)  # the supervisor's warning bit
    limit = s.supervisor.limits.input_max_age_ms * 1e-3
    assert abs(g["gap_ms"] - 1e3 * (gap + DT)) < 1.5  # last sample before to first after
    assert 0 < g["stale_t_s"] - g["last_sample_t_s"] - limit <= DT + 1e-9  # force-only one tick after the watchdog age
    assert abs(g["fusion_t_s"] - g["back_t_s"] - (s._rewarm_n - 1) * DT) < 1e-9  # re-warm: 200 samples at 1 kHz
    during = (t >= g["stale_t_s"] - 1e-9) & (t < g["fusion_t_s"] - 1e-9)
    assert np.all(fo[during]) and not np.any(fo[(t > 0.8) & ~during & (t < s.supervisor.t_trip_s)])
    # the chain continues on the samples after the gap: every sample of training reached it
    assert s.loop.emg_samples == r.metrics["emg_chain"]["received_in_training"]
    in_gap = (t > g["last_sample_t_s"] + 1e-9) & (t < g["first_sample_t_s"] - 1e-9)
    assert in_gap.sum() == round(g["gap_ms"] * 1e-3 / DT) - 1 and np.all(tk["emg_n"][in_gap] == 0)  # none invented
