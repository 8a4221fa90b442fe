"""Links lost and recovered: who flies when the pilot's input or the simulator's states stop.

Two small state machines used by :class:`minmpc.service.daemon.ControlService`
(docs/sitl.md, "Link loss").

Pilot input — :class:`PilotAuthority`
-------------------------------------
The pilot's input is *fresh* while the latest accepted MANUAL_CONTROL /
RC_CHANNELS_OVERRIDE is at most ``COM_RC_LOSS_T`` old (default 0.5 s, PX4's
parameter and default): wall-clock age in real time, simulated time in
lockstep.  Before any input arrived it is not fresh either.

* **lost** (not fresh, while armed): authority goes to the automatic
  controller.  λ = min(λ_mode, :data:`LAMBDA_LOSS`) where λ_mode is what the
  blend mode chose (the PH index, or MI_NOBLEND_LAM with MI_NO_BLEND = 1), and
  the pilot's νʳ is replaced by hover-neutral sticks (roll = pitch = 0, thrust
  = m g / F_max).  :data:`LAMBDA_LOSS` = 1e-6 rather than the PH index's own
  lower bound sqrt(1 − μ1²) ≈ 0.141 (Table II): at 0.141 the stale or neutral
  sticks would still carry a seventh of the weight, while "authority to the
  automatic controller" means they carry none; 1e-6 is that for every purpose
  (the human cost term is 1e-6 of its normal weight) while staying strictly
  inside (0, 1) as the controller requires.  It is deliberately not the
  blender's clamp floor 1e-12 (BlenderSettings.lambda_floor), which eq 8 never
  reaches with Table II values (λ > 0.141) but a clamp could: λ = 1e-6 in a
  log or in MINMPC_BLEND says "pilot input lost" unambiguously.
* **recovering** (fresh again): the pilot's sticks are used at once, but λ
  comes back through a first-order filter of the blend mode's λ with time
  constant :data:`LAMBDA_RECOVERY_TAU_S` (2 s), and never above it:

      λ_k = min(λ_mode,k, λ_k−1 + (Δt / τ_r) (λ_mode,k − λ_k−1)).

  λ therefore rises by at most Δt/τ_r = 0.0075 per 15 ms step (0.5 /s), and
  any *decrease* of the PH index acts at once.  Recovery ends (state
  **pilot**, λ = λ_mode) at the first step where the filtered value reaches
  λ_mode or is within :data:`LAMBDA_HANDOVER_EPS` (1e-3) of it (the last rise
  is then ≤ 1e-3 / (1 − Δt/τ_r), still below Δt/τ_r).  The largest torque
  step comes at the hand-over, where the PH index takes over while the
  vehicle is accelerating under the returning sticks.  Measured in process
  (helix-novice, sticks lost at 4.0 s for 1.5 s, largest |Δτ| between
  consecutive steps, normal flight = 1 s .. the loss): a linear rate limit of
  1 /s gives 0.033 N·m at the hand-over against 0.0084 N·m in normal flight
  (roll stick 0.3); the filter with τ_r = 2 s gives 0.0033 N·m (roll 0.3,
  hand-over after 2.2 s at λ ≈ 0.63) and 0.0039 vs 0.0076 N·m (roll −0.3);
  τ_r = 1.5 s gave 0.0052 and 0.0064 N·m.
* a loss during recovery goes straight back to **lost**.

Simulator link — :class:`SimLinkWatch` (real time only)
-------------------------------------------------------
In real time every simulator state has a time ``t`` (sim clock) and an
arrival time ``a`` (service's monotonic clock).  The watch keeps the offset
o = min(a − t) seen so far; a state's *lateness* is a − t − o.  A state later
than ``stale_s`` (:data:`SIM_STALE_S`, 0.1 s ≈ 7 Δt) is **stale**: it is
dropped, nothing is computed or sent from it (counted ``stale_states``).  The
link is **lost** when no fresh state arrived for ``stale_s`` of wall time
(counted ``events``); while it is lost, only a state at most ``restore_s``
(:data:`SIM_RESTORE_S`, 0.03 s = 2 Δt) late counts as fresh, and the first one
**restores** the link: the service restarts the controller from it (as on
arming).  A simulator that was stopped (SIGSTOP) and catches up by
integrating the missed periods back to back thus has its backlog dropped, and
control resumes from a state that is current again.  If states arrive late
by the same amount (within ``restore_s``) over ``rebase_s``
(:data:`SIM_CLOCK_REBASE_S`, 1 s) of *sim* time without a fresh one — a
simulator whose clock was re-based — the offset is re-estimated from the
newest state (``rebases``).  A backlog of the service's own (its loop stalled
and the socket filled) never qualifies: it is read faster than real time and
ever less late, and a stall between two reads makes the lateness jump, so its
states are dropped, never re-based onto; sim time going backwards (a new simulator
run) resets the offset.  A state of the same sim time as the previous one
comes from a simulator whose clock is held — a real-time simulator at rest
until its first armed command re-publishes state 0 every period — and is
fresh: it re-bases the offset to its own arrival (``held_states``), so
neither the rest nor the clock starting after it looks like lateness.

In lockstep the simulator waits for each command, so a state cannot be stale;
the watch is not used there (the simulator's own resend after 0.25 s and its
30 s timeout cover a lost link).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

log = logging.getLogger(__name__)

__all__ = [
    "LAMBDA_HANDOVER_EPS", "LAMBDA_LOSS", "LAMBDA_RECOVERY_TAU_S", "SIM_CLOCK_REBASE_S", "SIM_RESTORE_S",
    "SIM_STALE_S",
    "PilotAuthority", "SimLinkWatch",
]

LAMBDA_LOSS = 1e-6
"""λ while the pilot's input is lost: the pilot's (neutral) sticks have no weight (see module docstring)."""
LAMBDA_RECOVERY_TAU_S = 2.0
"""Time constant (s) of the first-order filter that brings λ back after the input returns."""
LAMBDA_HANDOVER_EPS = 1e-3
"""Recovery ends when the filtered λ is within this of the blend mode's λ."""
SIM_STALE_S = 0.1
"""Real time: a state later than this (s) is stale; no fresh state for this long is a lost link."""
SIM_RESTORE_S = 0.03
"""Real time: while the link is lost, only a state at most this late (s, 2 Δt) restores it."""
SIM_CLOCK_REBASE_S = 1.0
"""Real time: states late for this long (s) with no fresh one re-base the sim-clock offset."""


class PilotAuthority:
    """λ while the pilot's input is lost and while it returns (see the module docstring).

    Call :meth:`update` once per controller step (while armed) with whether the
    input is fresh and the λ the blend mode chose; it returns the cap for
    :meth:`minmpc.service.mistep.MiStep.feedback` (None: no cap).  States:
    ``"automatic"`` (input lost, or none yet), ``"recovering"`` and ``"pilot"``;
    the first :meth:`update` starts in ``"pilot"`` if the input is fresh, else in
    ``"automatic"`` (no loss counted), and input that first arrives later is
    brought in through the recovery filter like returning input.
    """

    PILOT = "pilot"
    AUTOMATIC = "automatic"
    RECOVERING = "recovering"

    def __init__(self, lambda_loss: float = LAMBDA_LOSS, recovery_tau_s: float = LAMBDA_RECOVERY_TAU_S,
                 handover_eps: float = LAMBDA_HANDOVER_EPS) -> None:
        if not (0.0 < lambda_loss < 1.0):
            raise ValueError(f"lambda_loss must lie strictly inside (0, 1), got {lambda_loss!r}")
        if not (math.isfinite(recovery_tau_s) and recovery_tau_s > 0):
            raise ValueError(f"recovery_tau_s must be positive, got {recovery_tau_s!r}")
        if not (0.0 <= handover_eps < 1.0):
            raise ValueError(f"handover_eps must lie in [0, 1), got {handover_eps!r}")
        self.lambda_loss = float(lambda_loss)
        self.recovery_tau_s = float(recovery_tau_s)
        self.handover_eps = float(handover_eps)
        self.state: str | None = None  # before the first update
        self.had_input = False
        self.losses = 0
        self.lam: float | None = None  # the λ of the latest step
        self.ramps = 0  # controller starts handed to the pilot through the filter (:meth:`ramp_from`)
        self._ramp: tuple[float, int] | None = None  # (λ to start from, steps of the hold) for the next update
        self._hold_left = 0  # steps of the blender's initial hold still to come in this recovery

    def ramp_from(self, lam_start: float, hold_steps: int = 0) -> None:
        """The controller (re)starts with the pilot's sticks live: hand λ to the pilot through the filter.

        Called when the controller starts other than at the scenario's own start — armed by a
        ground station (a joystick already streaming), or mid-flight (a restarted service, the
        simulator link back).  If the input is fresh at the next :meth:`update`, recovery starts
        there from ``lam_start`` (the blender's λ_initial, 0.5, which it holds for the first
        ``hold_steps`` steps after the start; no hand-over before those are over) instead of
        giving the pilot the PH index at once; λ then rises by at most Δt/τ_r per step, as for
        returning input.  Without fresh input it changes nothing (automatic control until input
        arrives, then the filter from the loss value).
        """
        if not (0.0 < lam_start < 1.0):
            raise ValueError(f"lam_start must lie strictly inside (0, 1), got {lam_start!r}")
        if isinstance(hold_steps, bool) or not isinstance(hold_steps, int) or hold_steps < 0:
            raise ValueError(f"hold_steps must be an int >= 0, got {hold_steps!r}")
        self._ramp = (float(lam_start), hold_steps)

    @property
    def input_lost(self) -> bool:
        """True while λ is held at the loss value (input lost, or none yet)."""
        return self.state in (self.AUTOMATIC, None)

    def max_rise_per_step(self, dt_s: float) -> float:
        """Upper bound of λ_k − λ_k−1 while recovering: Δt / τ_r."""
        return min(dt_s / self.recovery_tau_s, 1.0)

    def update(self, fresh: bool, lam_mode: float, dt_s: float) -> tuple[float | None, str | None]:
        """One step: ``(lam_cap, transition)``.

        ``transition``: ``"ramp"`` when a start asked for by :meth:`ramp_from` begins recovery
        from the start value, ``"lost"`` when input that had been fresh goes stale (counted in
        :attr:`losses`; the initial "no input yet" state is not a loss), ``"restored"``
        when it is fresh again, ``"first_input"`` when the first input arrives after
        steps without any, ``"handover"`` when recovery ends (λ = λ_mode from this
        step on), else None.
        """
        transition = None
        if self.state is None:  # first step: fresh input gives the pilot authority at once, as without a loss
            self.state = self.PILOT if fresh else self.AUTOMATIC
        ramp, self._ramp = self._ramp, None
        if ramp is not None and fresh and self.state != self.AUTOMATIC:
            # a start with live sticks: the pilot gets λ back through the filter from the start value
            self.state = self.RECOVERING
            self.lam, self._hold_left = ramp
            self.ramps += 1
            transition = "ramp"
        if not fresh:
            self._hold_left = 0  # (a recovery after this loss starts from the loss value, no hold)
            if self.state != self.AUTOMATIC:
                self.state = self.AUTOMATIC
                self.losses += 1
                transition = "lost"
            self.lam = min(lam_mode, self.lambda_loss)
            return self.lambda_loss, transition
        if self.state == self.AUTOMATIC:
            self.state = self.RECOVERING
            transition = "restored" if self.had_input else "first_input"
            if self.lam is None:
                self.lam = min(lam_mode, self.lambda_loss)
        self.had_input = True
        if self.state == self.RECOVERING:
            prev = self.lam if self.lam is not None else self.lambda_loss
            if self._hold_left > 0:
                # the blender holds λ_initial: λ_mode is not the PH index yet, so no hand-over to it
                self._hold_left -= 1
                self.lam = min(prev, lam_mode)
                return self.lam, transition
            cand = prev + self.max_rise_per_step(dt_s) * (lam_mode - prev)
            if lam_mode <= cand or lam_mode - cand <= self.handover_eps:
                self.state = self.PILOT
                transition = transition or "handover"
            else:
                self.lam = cand
                return cand, transition
        self.lam = lam_mode
        return None, transition


class SimLinkWatch:
    """Staleness of simulator states and loss of the simulator link, real time (module docstring)."""

    def __init__(self, stale_s: float = SIM_STALE_S, rebase_s: float = SIM_CLOCK_REBASE_S,
                 restore_s: float = SIM_RESTORE_S, clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(stale_s) and stale_s > 0):
            raise ValueError(f"stale_s must be positive, got {stale_s!r}")
        if not (math.isfinite(restore_s) and restore_s > 0):
            raise ValueError(f"restore_s must be positive, got {restore_s!r}")
        if not (math.isfinite(rebase_s) and rebase_s > 0):
            raise ValueError(f"rebase_s must be positive, got {rebase_s!r}")
        self.stale_s = float(stale_s)
        self.rebase_s = float(rebase_s)
        self.restore_s = min(float(restore_s), self.stale_s)
        self.clock = clock
        self.lost = False
        self.events = 0
        self.stale_states = 0
        self.rebases = 0
        self.held_states = 0
        self._offset: float | None = None
        self._last_t: float | None = None
        self._last_fresh: float | None = None
        self._late_since: float | None = None  # sim time of the first state of the current late run
        self._late_ref: float | None = None  # that state's lateness: a re-based clock keeps it constant
        self._was_held = False  # the last state was a resting simulator's (its clock held)

    def reset_clock(self) -> None:
        """Forget the sim-clock offset (a new simulator run)."""
        self._offset = None
        self._last_t = None
        self._late_since = None
        self._late_ref = None
        self._was_held = False

    def lateness_s(self, t_sim_s: float, now: float) -> float:
        """How much later than the earliest-seen offset a state of time ``t_sim_s`` arrives at ``now``."""
        return 0.0 if self._offset is None else (now - t_sim_s) - self._offset

    def on_state(self, t_sim_s: float, now: float | None = None) -> bool:
        """A complete state of sim time ``t_sim_s`` arrived: True if fresh (use it), False if stale (drop it).

        A fresh state while :attr:`lost` clears it (the caller compares before and after).
        """
        now = self.clock() if now is None else now
        if self._last_t is not None and t_sim_s < self._last_t:
            log.info("simulator time went back (%.3f -> %.3f s): sim clock offset reset", self._last_t, t_sim_s)
            self.reset_clock()
        held = self._last_t is not None and t_sim_s == self._last_t
        started = self._was_held and not held
        self._was_held = held
        self._last_t = t_sim_s
        x = now - t_sim_s
        if held:
            # A simulator at rest re-publishes its start state with its clock held (sim/simproc.py): that
            # instant is current whenever it arrives, and the clock it will start is based on now.
            self.held_states += 1
            self._offset = x
        if started:
            # ... and the first state of the started clock bases it: the rest state's offset dates from
            # before the first command started that clock (by the whole first step, 45 ms measured with a
            # slow solver), and the minimum below never raises it, so every state would have looked that
            # much older than it is (stale early, and mispredicted by the latency compensation)
            self._offset = x
        if self._offset is None or x < self._offset:
            self._offset = x
        late = x - self._offset
        if late > (self.restore_s if self.lost else self.stale_s):
            # A simulator whose clock was re-based sends states at its rate, all late by the same amount;
            # a backlog of our own (the loop stalled, the socket filled) arrives faster than real time
            # and ever less late, and a stall between two reads makes the lateness jump.  Only a lateness
            # constant (within restore_s) over rebase_s of *sim* time re-bases; never a backlog's state.
            if self._late_since is None or abs(late - self._late_ref) > self.restore_s:
                self._late_since, self._late_ref = t_sim_s, late
            if t_sim_s - self._late_since < self.rebase_s:
                self.stale_states += 1
                return False
            self.rebases += 1
            log.warning("simulator states late by %.3f s for over %.1f s: sim clock offset re-based", late,
                        self.rebase_s)
            self._offset = x
        self._late_since = self._late_ref = None
        self._last_fresh = now
        self.lost = False
        return True

    def check(self, now: float | None = None) -> bool:
        """True exactly when the link is declared lost now (no fresh state for ``stale_s``; counted)."""
        if self.lost or self._last_fresh is None:
            return False
        now = self.clock() if now is None else now
        if now - self._last_fresh > self.stale_s:
            self.lost = True
            self.events += 1
            return True
        return False

    def since_fresh_s(self, now: float | None = None) -> float:
        """Seconds since the latest fresh state (inf before any)."""
        if self._last_fresh is None:
            return math.inf
        return (self.clock() if now is None else now) - self._last_fresh
