"""The methods of the evaluation and what each one's onboard view is, live (:func:`sensing_tables`)
and offline (:func:`perception_of`).

The methods (all on the same world seeds: flight i flies ``seed + live.world_seed_offset + i``),
the paper's first (Section IV's list, as the paper defines them), then ours beside them
(:data:`METHODS`, one :class:`Method` each; flown live by :func:`experiments.harness.run_method`):

=====================  ==========================================================================
``brute_force``        exact planner on the true world with the true intent (no link, computed
                       offline on the same seeds: perfect knowledge is what it stands for)
``ppo``                the paper's PPO: trained with the intent on the truth (its state s_k: every
                       request and the true wind), flown onboard on the truth (``live.onboard_view
                       = "truth"``, perfect knowledge through no link)
``ppo_erroneous``      that same trained policy, unchanged, deciding on the ``sensing`` link's
                       current reports with value noise (sigmas from the scenario's ``[perception]``)
``ppo_delayed``        that same trained policy, unchanged, deciding on the scenario's own
                       ``sensing`` link (its delay, its contact windows)
``proposed``           the twin in the loop: it learns GAIL from the DBS's demonstrations received
                       over ``air``, and the DBS follows its actuations (the DBS's onboard PPO, the
                       paper's, on its delayed ``sensing`` view only as the timeout fallback)
``ppo_current``        beyond the paper: a PPO trained and flown on a perfect *current* sensing link
                       (every report as it is made: the requests announced so far, the wind as
                       last reported)
``ppo_erroneous_own``  beyond: a PPO trained on the erroneous view and flown on it (train as you fly)
``ppo_delayed_own``    beyond: a PPO trained on the scenario's sensing link's view and flown on it
``proposed_planned``   beyond: the twin planning (``twin --policy planned``): the intent inferred
                       from the demonstrations, the exact plan on the mirror's view at each decision
=====================  ==========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass

from .output import UsageError


@dataclass(frozen=True)
class Method:
    """One decision maker of the evaluation: what it flies and on what it decides."""

    label: str
    policy: str | None = None
    """The onboard PPO it flies: the perception (:func:`perception_of`) that PPO was trained on
    (the timeout fallback of the twin's methods); None: none (brute force)."""
    sensing: str | None = None
    """Its onboard view live: ``truth`` (perfect knowledge, no link), ``perfect`` (a sensing
    link with no delay and no noise), ``scenario`` (the scenario's own sensing link), ``noisy``
    (no delay, the scenario's value noise); None: not flown live (brute force)."""
    twin: str | None = None
    """The twin in the loop and its policy (``gail``: the paper's, ``planned``); None: no twin."""
    paper: bool = False
    """One of the paper's methods, as it defines them."""

    @property
    def view(self) -> str | None:
        """Its live onboard view as an offline perception (:func:`perception_of`)."""
        return {"truth": "truth", "perfect": "live", "scenario": "delayed", "noisy": "erroneous"}.get(self.sensing)


METHODS: dict[str, Method] = {
    "brute_force": Method("brute force", paper=True),
    "ppo": Method("PPO", "truth", "truth", paper=True),
    "ppo_erroneous": Method("PPO erroneous perception", "truth", "noisy", paper=True),
    "ppo_delayed": Method("PPO delayed perception", "truth", "scenario", paper=True),
    "proposed": Method("proposed (twin GAIL)", "truth", "scenario", "gail", paper=True),
    "ppo_current": Method("PPO, perfect current link", "live", "perfect"),
    "ppo_erroneous_own": Method("PPO erroneous, trained on its view", "erroneous", "noisy"),
    "ppo_delayed_own": Method("PPO delayed, trained on its view", "delayed", "scenario"),
    "proposed_planned": Method("twin planning on the inferred intent", "truth", "scenario", "planned"),
}
"""Every method, the paper's first (its Section IV list, as it defines them), then ours."""

PAPER_METHODS = tuple(m for m, d in METHODS.items() if d.paper)

ALL_METHODS = tuple(METHODS)

LABELS = {m: d.label for m, d in METHODS.items()}

TWIN_METHODS = tuple(m for m, d in METHODS.items() if d.twin)

SWEEP_METHODS = tuple(m for m in METHODS if m != "proposed_planned")
"""The methods of the sweeps of Figs. 6 and 8 (the planning twin has its rows in Figs. 1, 3, 5
and the regime map)."""


def sensing_tables(sc, method: str, delay: float | None = None, noise: float | None = None) -> dict:
    """The live onboard view of a method (:attr:`Method.sensing`) as scenario tables: the
    ``[links.sensing]`` override (``perfect``: no delay, always connected, no noise; ``noisy``:
    the same with the scenario's value noise, scaled by ``noise``, 1 = its ``[perception]``
    sigmas; ``scenario``: the scenario's own sensing link, its delay or ``delay``, and its
    contact windows), and ``live.onboard_view = "truth"`` for ``truth``."""
    p = sc.perception
    perfect = {"delay": 0.0, "contact_period": 0.0, "contact_window": 0.0}
    view = METHODS[method].sensing if method in METHODS else None
    live = {}
    if view == "truth":
        spec = dict(perfect)
        live = {"onboard_view": "truth"}
    elif view == "perfect":
        spec = dict(perfect)
    elif view == "noisy":
        k = 1.0 if noise is None else noise
        spec = {**perfect, "noise": {"wind_u": p.wind_noise_mps * k, "wind_v": p.wind_noise_mps * k,
                                     "request_times": p.request_time_noise_s * k}}
    elif view == "scenario":
        spec = {"delay": float(sc.sensing_delay_s if delay is None else delay)}
    else:
        raise UsageError(f"no live run for method {method!r}")
    if delay is not None:
        spec["delay"] = float(delay)
    return {"links.sensing": spec, **({"live": live} if live else {})}


def perception_of(sc, kind: str):
    """The offline perception a policy of ``kind`` sees (what the method's sensing link brings
    live): :meth:`physical.perception.Perception.named`."""
    from physical.perception import Perception

    try:
        return Perception.named(sc, kind)
    except ValueError as e:
        raise UsageError(str(e)) from None
