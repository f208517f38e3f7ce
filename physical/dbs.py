"""The DBS: one live flight in the true world, decision by decision, and its onboard
controller.

A :class:`Flight` holds the true world of one flight and the DBS's state in the flight core
(:mod:`physical.core`).  It moves through decision points: launch (t = 0) and every
departure from a cluster.  At a decision point the DBS follows the twin's actuation for that
step if a valid one is there; otherwise it holds (circling, eq. 5 energy; on the ground at
the origin) for up to the actuation timeout, then falls back to its onboard controller,
which sees only its own perception (what came over the `sensing` link).  Whatever the
source, the DBS's energy guard (:func:`physical.core.step`) sends it home instead of a
cluster it could not serve and still get home from.

Every decision is logged with its source (``twin``, ``onboard``) and the perception age.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import model
from .core import HOME, Batch, State, action_mask, evaluate_targets, step, utility_of
from .fleet import Fleet, Sim
from .observation import observe
from .policies import greedy
from .world import View, World


@dataclass(frozen=True)
class ExpertFlight:
    """The DBS's own optimal flight of a world (planner on perfect knowledge, true intent),
    per decision: the observation the policy encoding gives on the truth, the action, the
    action mask, and the DBS's state when it decided (time, energy used, users served at the
    visit the action led to): what a twin needs to encode the flight in its own view."""

    sequence: tuple
    observations: list
    actions: list
    masks: list
    times: list
    energies: list
    served: list


def expert_flight(world: World, weights, origin=None, battery_j: float | None = None) -> ExpertFlight:
    """The DBS's optimal flight of ``world``; its last action is home (0).  ``origin``,
    ``battery_j``: a fleet member's (:func:`physical.fleet.member`), flying the world alone."""
    from .fleet import seen_by
    from .planner import solve

    truth = seen_by(Batch.stack([View.truth(world)]), origin, battery_j)
    plan = solve(truth, weights)
    st = State.start([0], world.n_clusters)
    q = list(plan.sequence)
    obs, acts, masks, times, energies, served = [], [], [], [], [], []
    while not st.done[0]:
        tg = evaluate_targets(truth, st)
        while q and not tg.feasible[0, q[0]]:
            q.pop(0)
        a = q.pop(0) + 1 if q else HOME
        obs.append(observe(truth, st, tg)[0])
        masks.append(action_mask(tg)[0])
        acts.append(a)
        times.append(float(st.t[0]))
        energies.append(float(st.e[0]))
        st, now, _ = step(truth, st, np.array([a]), tg)
        served.append(float(now[0]))
    return ExpertFlight(plan.sequence, obs, acts, masks, times, energies, served)


def hold(batch: Batch, state: State, dt: float) -> State:
    """Wait ``dt`` seconds at the current node: circling over a cluster costs eq. (5)
    energy at ground speed; on the ground at the origin it costs nothing."""
    p = batch.params
    new = state.copy()
    airborne = (state.node != HOME) & ~state.done
    new.t = state.t + np.where(~state.done, dt, 0.0)
    new.e = state.e + np.where(airborne, model.circular_energy(dt, p.ground_speed, p.circle_radius, p.c1, p.c2), 0.0)
    return new


class OnboardController:
    """The DBS's own decision maker on its own perception.

    ``policy`` is a TorchScript file path (``obs float32 [N, D], mask bool [N, C+1] ->
    actions int64 [N]``), any callable with that signature, or None for greedy.
    """

    def __init__(self, policy=None, n_clusters: int | None = None):
        """``n_clusters``: refuse a policy file made for another cluster count
        (:class:`physical.policy_file.PolicyFileError`)."""
        self.kind = "greedy"
        self._fn = None
        if isinstance(policy, str):
            from .policy_file import load_torchscript  # imports torch, only for the onboard policy file

            self._fn, self.kind = load_torchscript(policy, n_clusters), f"policy {policy}"
        elif callable(policy):
            self._fn, self.kind = policy, "policy"

    def decide(self, view: View | Batch, state: State) -> int:
        vb = view if isinstance(view, Batch) else Batch.stack([view])
        tg = evaluate_targets(vb, state)
        mask = action_mask(tg)
        if self._fn is None:
            return int(greedy(vb, state, tg, mask)[0])
        a = int(np.asarray(self._fn(observe(vb, state, tg), mask)).reshape(-1)[0])
        return a if mask[0, a] else HOME


@dataclass
class Decision:
    step: int
    t: float
    action: int
    source: str
    perception_age: float
    waited: float
    overridden: bool


@dataclass
class Flight:
    """One DBS's flight in its true world (times flight-local: launch at 0).

    The flight is a DBS of a :class:`physical.fleet.Sim` of one episode (``sim``, shared by
    the fleet's flights of the same world; default a fleet of this DBS alone), so that a
    request another DBS has served is gone for this one: a visit is evaluated when the DBS
    arrives (:meth:`arrived`), with what the others served by then taken out."""

    flight: int
    world: World
    weights: np.ndarray
    sim: Sim | None = None
    dbs: int = 0
    truth: Batch = field(init=False)
    step_no: int = 0
    phase: str = "pre"  # pre -> deciding -> enroute -> ... -> done
    decide_at: float = 0.0  # next decision time
    arrive_at: float = np.inf  # next arrival (telemetry) time
    waited: float = 0.0
    decisions: list = field(default_factory=list)

    def __post_init__(self):
        if self.sim is None:
            self.sim = Sim(Fleet.of(Batch.stack([View.truth(self.world)]), [self.weights]))
        self.truth = self.sim.fleet.truths[self.dbs]

    @property
    def state(self) -> State:
        """The DBS's own state (what it served; not what the others did)."""
        return self.sim.states[self.dbs].take(np.array([0]))

    @property
    def done(self) -> bool:
        return bool(self.sim.states[self.dbs].done[0])

    def utility(self) -> float:
        return float(utility_of(self.truth, self.weights, self.state)[0])

    def decide(self, action: int, source: str, perception_age: float) -> None:
        """Take a decision at the current decision point and fly it: to a cluster (arriving at
        :attr:`arrive_at`), or home (also when the energy guard overrides the cluster)."""
        st = self.sim.state(self.dbs, [0])
        tg = evaluate_targets(self.truth, st)
        home = bool(self.sim.decide(self.dbs, [0], [int(action)], tg)[0])
        self.decisions.append(Decision(self.step_no, float(st.t[0]), int(action), source,
                                       float(perception_age), self.waited, home and int(action) != HOME))
        if home:
            self.phase, self.arrive_at, self.decide_at = "done", np.inf, np.inf
        else:
            self.phase = "enroute"
            self.arrive_at = float(self.sim.arrive[self.dbs, 0])
            self.decide_at = np.inf  # known at the arrival
        self.step_no += 1
        self.waited = 0.0

    def arrived(self) -> None:
        """At :attr:`arrive_at`: serve what is left there, reach the next decision point."""
        self.sim.reach(self.dbs, [0])
        self.arrive_at = np.inf
        if self.done:  # the energy guard sent it home from where it decided (a fleet's rare case)
            self.phase, self.decide_at = "done", np.inf
            self.decisions[-1].overridden = True
        else:
            self.phase, self.decide_at = "deciding", float(self.sim.states[self.dbs].t[0])

    def hold_until(self, t: float) -> None:
        """Wait at the decision point until local time ``t`` (no actuation yet)."""
        st = self.state
        dt = t - float(st.t[0])
        if dt > 0:
            self.sim.states[self.dbs].put(np.array([0]), hold(self.truth, st, dt))
            self.waited += dt
            self.decide_at = float(self.sim.states[self.dbs].t[0])

    def home_still_feasible_after(self, dt: float) -> bool:
        """Could the DBS still fly home within E and T after holding ``dt`` more seconds?"""
        from .core import home_leg

        st = hold(self.truth, self.state, dt)
        t_h, e_h = home_leg(self.truth, st)
        p = self.truth.params
        return bool(model.energy_feasible(st.e, e_h, p.energy_j)[0] and st.t[0] + t_h[0] <= p.horizon_s)

    def summary(self, counts_by: Callable | None = None) -> dict:
        src = [d.source for d in self.decisions]
        return {
            "flight": self.flight,
            "world_seed": self.world.seed,
            "utility": round(self.utility(), 6),
            "nodes": [d.action for d in self.decisions],
            "twin": src.count("twin"),
            "onboard": src.count("onboard"),
            "overridden": sum(d.overridden for d in self.decisions),
            "energy_wh": round(float(self.state.e[0]) / 3600.0, 3),
            "duration_s": round(float(self.state.t[0]), 1),
            "decisions": [d.__dict__ for d in self.decisions],
        }
