"""The dynamic filters on the simulator (true lumped parameters).

Scenarios, given / when / then:
- open loop: disturbances off, the estimator started on the true state and fed only the
  FC's commands (through the product's inverse mixer) and the z gyro, with every
  measurement update disabled, tracks the true rate, angular acceleration, velocity and
  inertial acceleration over a short horizon of the figure-eight;
- 10 Hz motion capture with 1 kHz output: no jump at the position fusions;
- gate lock-out (regression): with the process noise scaled by 0.1 and 10 Hz fixes the
  filter used to become overconfident, reject every fix and never recover (position error
  ~metres); now a rejection timeout resets the position to the fix, the error stays bounded;
- figure-eight with all disturbances on: prints the RMSE (the issue's targets guide tuning;
  not asserted here beyond sanity).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from _filters_sim import arrays, filter_config, rmse, run, sim_config, true_model
from dynest.filters import DynamicEstimator
from dynest.filters.layout import Trans


def test_open_loop_prediction_tracks_truth():
    cfg = sim_config("figure_eight", calm=True)
    fcfg = filter_config(cfg, gyro_std_rad_s=1e6, accel_std_m_s2=1e6, gyro_gate=1e9,
                         accel_gate=1e9)
    est = DynamicEstimator(true_model(cfg), fcfg)
    ests, truths, est = run(cfg, 2.0, attitude=False, position=False, est=est)
    # the first fix never came: p started at 0; compare velocity and derivatives
    w = rmse(ests, truths, "omega_frd_rad_s", skip=0)
    al = rmse(ests, truths, "alpha_frd_rad_s2", skip=0)
    v = rmse(ests, truths, "vel_ned_m_s", skip=0)
    a = rmse(ests, truths, "accel_ned_m_s2", skip=0)
    print("open loop 2 s: omega", w, "alpha", al, "vel", v, "accel", a)
    e_w = np.array([e.omega_frd_rad_s for e in ests])
    assert np.all(w[:2] < 0.1 * np.std(e_w[:, :2], axis=0) + 0.01)
    assert np.all(al[:2] < 0.3)
    assert np.all(v < 0.05)
    assert np.all(a < 0.1)


def test_10hz_position_with_1khz_output_is_smooth():
    cfg = sim_config("figure_eight", mocap_rate_hz=10.0)
    ests, truths, _ = run(cfg, 6.0)
    p = np.array([e.pos_ned_m for e in ests])[1000:]
    v = np.array([e.vel_ned_m_s for e in ests])[1000:]
    # the step beyond what the velocity explains, at every tick (fusions included)
    jump = np.abs(p[1:] - p[:-1] - 0.5 * (v[1:] + v[:-1]) * 1e-3).max()
    print("max position jump beyond v dt (m):", jump)
    # a zero-order hold of the fixes would step by |v| / 10 Hz ~ 0.1-0.3 m here
    assert jump < 0.015
    dv = np.abs(np.diff(v, axis=0)).max()
    print("max velocity step (m/s):", dv)
    assert dv < 0.05


def _q_scaled(fcfg, factor: float):
    psd = {f.name: getattr(fcfg, f.name) * factor for f in dataclasses.fields(fcfg)
           if f.name.endswith("_psd")}
    return dataclasses.replace(fcfg, **psd)


def _current_rejection_streak_s(est) -> float:
    st = est.status["position"]
    if not st.consecutive_rejected or st.time_first_rejected_us is None:
        return 0.0
    return (st.timestamp_us - st.time_first_rejected_us) * 1e-6


def test_position_gate_lockout_with_low_process_noise_at_10hz_resets_and_stays_bounded():
    # given Q x 0.1 and 10 Hz motion capture on the figure-eight (all disturbances on)
    cfg = sim_config("figure_eight", mocap_rate_hz=10.0)
    fcfg = _q_scaled(filter_config(cfg), 0.1)
    # when run for 4 s
    ests, truths, est = run(cfg, 4.0, fcfg)
    # then the position error stays bounded and the gate either never locked or was reset
    e, t = arrays(ests, truths, "pos_ned_m")
    err = np.linalg.norm(e - t, axis=1)[500:]  # after the first fix has settled
    st = est.status["position"]
    print("max / final position error (m):", err.max(), err[-1], "resets:", st.reset_counter,
          "rejections:", dict(est.rejections))
    assert err.max() < 0.3 and err[-1] < 0.05
    timeout = fcfg.position_reset_timeout_s
    assert st.reset_counter >= 1 or st.n_rejected == 0
    assert est.rejections["position_reset"] == st.reset_counter == est.reset_counter
    if st.reset_counter:
        assert st.reset_reason == "gate_timeout" and st.time_last_reset_us is not None
    assert _current_rejection_streak_s(est) < timeout + 0.2  # not locked at the end
    for P in est.covariances():
        np.linalg.cholesky(P)


def test_figure_eight_accuracy_report():
    for rate in (300.0, 10.0):
        cfg = sim_config("figure_eight", mocap_rate_hz=rate)
        ests, truths, est = run(cfg, 10.0)
        acc = rmse(ests, truths, "accel_ned_m_s2")
        om = rmse(ests, truths, "omega_frd_rad_s")
        pos = rmse(ests, truths, "pos_ned_m")
        vel = rmse(ests, truths, "vel_ned_m_s")
        print(f"\nfigure-eight, mocap {rate:g} Hz: accel NED RMSE {acc.round(4)} "
              f"(mean {acc.mean():.4f}); omega RMSE {om.round(4)} (x,y mean "
              f"{om[:2].mean():.4f}); pos {pos.round(4)}; vel {vel.round(4)}; "
              f"rejections {dict(est.rejections)}; u_T_bias {est.trans.x[Trans.U_BIAS]:.3f}")
        assert np.all(np.isfinite(acc)) and acc.mean() < 1.0
        assert om[:2].mean() < 0.2
        assert pos.mean() < 0.05
