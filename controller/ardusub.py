"""A thrusters-only depth hold in the manner of ArduSub's ALT_HOLD: the baseline users would pick.

ArduSub (ArduSub/mode_althold.cpp, libraries/AC_AttitudeControl/AC_PosControl.cpp,
4.x parameter names, Sub defaults) runs, at 400 Hz, in cm and cm/s with z up:

    vel_t = sqrt_controller(z_t - z, POSZ_P = 3.0, PILOT_ACCEL_Z = 100 cm/s^2), |vel_t| <= 500 cm/s
    acc_t = AC_PID_Basic(vel_t, vel): P = VELZ_P 8.0 on the error low-passed at FLTE 5 Hz, I = 0
    thr   = AC_PID(acc_t, acc): P = ACCZ_P 0.5, I = ACCZ_I 0.1, D = 0, error low-passed at FLTE 20 Hz,
            the integrator clamped to IMAX (raised to hover * 1000 = 500 "so it can overpower
            hover throttle") and only allowed to shrink while the motors are at a limit;
            thr = 0.001 * PID + throttle_hover (0.5)
    motors: throttle low-passed at 2 Hz, clamped to 0..1; thrust = 2 (thr - 0.5) in -1..1;
            within 1 m of the surface the upward thrust is limited to
            SURFACE_MAX_THR (0.1) + 0.9 * depth / 1 m.

The sqrt limiter: linear (P e) within |e| <= a/P^2, beyond it sqrt(2 a (|e| - a/(2 P^2))),
and never more than |e|/dt (no overshoot in the last step).  The low-pass
filters are ArduPilot's: alpha = dt / (dt + 1/(2 pi f)).

This module does the same arithmetic with the same defaults
(ControllerParams.ardusub_*), with these differences, each for a reason:

* Rate: one step per control tick (rate_hz, 10 Hz by default), not 400 Hz,
  because the depth arrives at the control rate and the other controllers
  are compared at the same rate.  The filters keep their corner
  frequencies (ArduPilot's alpha formula is defined for any dt).
* Velocity and acceleration: ArduSub takes them from its EKF (baro and IMU)
  and the IMU's earth-frame acceleration.  Here there is only depth, so a
  steady-state Kalman filter for a constant-acceleration model driven by
  white jerk gives z, w and a (controller/estimator.py).  Its acceleration lags
  the IMU's, which costs phase in the innermost loop.
* Thrust: the throttle's -1..1 thrust is mapped to force with this vehicle's
  authority, alpha2 * pwm_max = 34.3 N (ArduSub maps it to PWM
  1500 +- 400 us, which is the same thing as a PWM percent -100..100), then
  quantised to the same PWM steps as every controller here (nearest, or
  sigma-delta when pwm_quantiser says so).
* Setpoint: the depth target is taken as given each tick (ArduSub, fed a
  target by SET_POSITION_TARGET, steps its position target the same way);
  there is no pilot climb-rate input and no velocity feedforward.
* Units: inputs and outputs are SI, depth positive down; inside, the law
  works in cm with z up, as ArduSub does, so the gains are ArduSub's numbers.
* The ballast is never used (ArduSub knows no ballast).

Plain floats on the hot path; the Kalman gains are computed once (controller/estimator.py, plain floats).
"""
from __future__ import annotations

import math

from .complementary import ControlOutput
from .design import ControllerParams, check_options
from .estimator import DepthKalman
from .quantise import quantise_pwm
from .parts.quantisers import SigmaDeltaPWM

SURFACE_MAX_THR = 0.1          # ArduSub SURFACE_MAX_THR default
HOVER_THROTTLE = 0.5           # MOT_THST_HOVER, forced to 0.5 on a Sub ("ROVs are neutral buoyancy")


def lowpass_alpha(dt_s: float, cutoff_hz: float) -> float:
    """ArduPilot's calc_lowpass_alpha_dt: 1 (no filtering) when the cutoff is 0."""
    if cutoff_hz <= 0.0 or dt_s <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt_s / (dt_s + rc)


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """ArduPilot's sqrt_controller (AP_Math/control.cpp)."""
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error) if error != 0.0 else 0.0
    else:
        linear_dist = second_ord_lim / (p * p)
        if error > linear_dist:
            rate = math.sqrt(2.0 * second_ord_lim * (error - 0.5 * linear_dist))
        elif error < -linear_dist:
            rate = -math.sqrt(2.0 * second_ord_lim * (-error - 0.5 * linear_dist))
        else:
            rate = error * p
    if dt > 0.0:
        lim = abs(error) / dt
        if rate > lim:
            rate = lim
        elif rate < -lim:
            rate = -lim
    return rate


class ArduSubDepthController:
    """ALT_HOLD-style cascade with the interface of ComplementaryController (step/reset/state/retune)."""

    def __init__(self, params: ControllerParams | None = None):
        p = params or ControllerParams(law="ardusub")
        self._load(p)
        self.reset()

    def _load(self, p: ControllerParams) -> None:
        check_options(p)                  # the declared ranges: the rate, the estimator's noise and jerk, ...
        if p.law != "ardusub":
            raise ValueError(f"law {p.law!r}: ArduSubDepthController is law 'ardusub'")
        est = DepthKalman(p.rate_hz, p.estimator_noise_m, p.estimator_jerk_m_s3)
        self.params = p
        self.rate_hz = p.rate_hz
        self._dt = dt = 1.0 / p.rate_hz
        self._est_new = est
        self._pos_p = p.ardusub_pos_p
        self._acc_lim_cm = 100.0 * p.ardusub_accel_max_m_s2
        self._speed_cm = 100.0 * p.ardusub_speed_max_m_s
        self._vel_p, self._vel_i, self._vel_imax = p.ardusub_vel_p, p.ardusub_vel_i, p.ardusub_vel_imax
        self._a_vel = lowpass_alpha(dt, p.ardusub_vel_filt_hz)
        self._acc_p, self._acc_i, self._acc_d = p.ardusub_acc_p, p.ardusub_acc_i, p.ardusub_acc_d
        # "ensure imax is always large enough to overpower hover throttle"
        self._acc_imax = max(p.ardusub_acc_imax, HOVER_THROTTLE * 1000.0)
        self._a_acc = lowpass_alpha(dt, p.ardusub_acc_filt_hz)
        self._a_thr = lowpass_alpha(dt, p.ardusub_thr_filt_hz)
        self._fmax = p.alpha2_n * p.pwm_max_pct
        self._alpha2, self._pwm_step, self._pwm_max = p.alpha2_n, p.pwm_step_pct, p.pwm_max_pct
        self._sd = p.pwm_quantiser == "sigma-delta"
        old = getattr(self, "_pwm", None)
        self._pwm = SigmaDeltaPWM(p.alpha2_n, p.pwm_step_pct, p.pwm_max_pct, p.pwm_sd_leak_s, p.rate_hz)
        if old is not None:
            self._pwm.take_over(old)

    def reset(self) -> None:
        self._est = self._est_new
        self._est.reset()
        self._ev = 0.0          # velocity error, filtered, cm/s
        self._iv = 0.0          # velocity integrator, cm/s^2
        self._ea = 0.0          # acceleration error, filtered, cm/s^2
        self._ia = 0.0          # acceleration integrator (throttle * 1000)
        self._da = 0.0          # derivative of the acceleration error
        self._thr = HOVER_THROTTLE
        self._lim_lo = False    # motors at a limit on the last output (thrust down / up)
        self._lim_hi = False
        self._reset_filter = True
        self._pwm.reset()
        self._last_e = 0.0
        self._last_u = 0.0
        self._vel_t = 0.0
        self._acc_t = 0.0

    def state(self) -> dict:
        est = self._est
        return {
            "law": "ardusub",
            "depth_est_m": est.z, "heave_est_m_s": est.w, "accel_est_m_s2": est.a,
            "vel_target_cm_s": self._vel_t, "accel_target_cm_s2": self._acc_t,
            "vel_error_cm_s": self._ev, "vel_integrator": self._iv,
            "accel_error_cm_s2": self._ea, "accel_integrator": self._ia,
            "throttle": self._thr, "limit_lower": self._lim_lo, "limit_upper": self._lim_hi,
            "pwm_error_n": self._pwm.e,
            "last_error_m": self._last_e, "last_u_c_n": self._last_u,
            "force_limit_n": self._fmax, "rate_hz": self.rate_hz, "allocation": "thrusters-only",
        }

    def retune(self, params: ControllerParams) -> None:
        """New gains live: the integrators, filters and estimate carry on (no bump: same throttle)."""
        if params.law != "ardusub":
            raise ValueError("the control law cannot be changed while running")
        if params.rate_hz != self.rate_hz:
            raise ValueError("the control rate cannot be changed while running")
        est = self._est
        self._load(params)                     # raises before anything changes
        self._est_new.take_over(est)
        self._est = self._est_new
        self._ia = max(-self._acc_imax, min(self._acc_imax, self._ia))
        self._iv = max(-self._vel_imax, min(self._vel_imax, self._iv))

    # -- the hot path ---------------------------------------------------------------
    preview_s = 0.0          # ArduSub's depth hold does not look ahead

    def step(self, depth_setpoint_m: float, depth_m: float, setpoint_ahead_m: float | None = None,
             fresh: bool = True) -> ControlOutput:
        e = depth_setpoint_m - depth_m
        if e - e != 0.0:
            return ControlOutput(e, 0.0, 0.0, 0.0, 0, 0, True)
        est = self._est
        est.update(depth_m, fresh)
        dt = self._dt
        # position (AC_P_1D + sqrt controller), cm, z up: error = target alt - alt = z - z_d
        pos_err = 100.0 * (est.z - depth_setpoint_m)
        vt = sqrt_controller(pos_err, self._pos_p, self._acc_lim_cm, dt)
        sp = self._speed_cm
        if vt > sp:
            vt = sp
        elif vt < -sp:
            vt = -sp
        # velocity (AC_PID_Basic)
        raw = vt - (-100.0 * est.w)
        if self._reset_filter:
            self._ev = raw
        else:
            self._ev += self._a_vel * (raw - self._ev)
        ev = self._ev
        if self._vel_i != 0.0:
            if not ((self._lim_lo and ev < 0.0) or (self._lim_hi and ev > 0.0)):
                iv = self._iv + ev * self._vel_i * dt
                self._iv = max(-self._vel_imax, min(self._vel_imax, iv))
        else:
            self._iv = 0.0
        at = self._vel_p * ev + self._iv
        # acceleration (AC_PID), throttle
        raw = at - (-100.0 * est.a)
        last = self._ea
        if self._reset_filter:
            self._ea = raw
            self._da = 0.0
            self._reset_filter = False
        else:
            self._ea += self._a_acc * (raw - self._ea)
            self._da = (self._ea - last) / dt          # FLTD = 0: unfiltered
        ea = self._ea
        ia = self._ia
        limited = self._lim_lo or self._lim_hi
        if self._acc_i != 0.0:
            if not limited or (ia > 0.0 and ea < 0.0) or (ia < 0.0 and ea > 0.0):
                ia += ea * self._acc_i * dt
                imax = self._acc_imax
                ia = imax if ia > imax else (-imax if ia < -imax else ia)
        else:
            ia = 0.0
        self._ia = ia
        thr_in = 0.001 * (self._acc_p * ea + ia + self._acc_d * self._da) + HOVER_THROTTLE
        # motors: 2 Hz throttle filter, 0..1, thrust -1..1, the surface limit on upward thrust
        thr = self._thr + self._a_thr * (thr_in - self._thr)
        thr = 0.0 if thr < 0.0 else (1.0 if thr > 1.0 else thr)
        self._thr = thr
        thrust = 2.0 * (thr - HOVER_THROTTLE)
        z = est.z
        up_max = SURFACE_MAX_THR + (1.0 - SURFACE_MAX_THR) * (0.0 if z < 0.0 else (1.0 if z > 1.0 else z))
        self._lim_hi = thrust >= up_max
        self._lim_lo = thrust <= -1.0
        if thrust > up_max:
            thrust = up_max
        u2 = -thrust * self._fmax                      # force, positive down
        if self._sd:
            pwm = self._pwm.step(u2)
        else:
            pwm = quantise_pwm(u2, self._alpha2, self._pwm_step, self._pwm_max)
        self._vel_t, self._acc_t = vt, at
        self._last_e, self._last_u = e, u2
        return ControlOutput(e, u2, 0.0, u2, 0, pwm, self._lim_lo or self._lim_hi)
