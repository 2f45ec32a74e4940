"""The block path through the runtime on the simulated robot (sEMG at the loop rate): the same
code as the one-sample path, bit for bit, and the same as the chain run offline on the record."""
import numpy as np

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
