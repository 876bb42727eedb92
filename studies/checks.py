"""Whether a parsed study can run at all, checked before its storage is touched.

Every trial of a study that cannot run fails the same way, and each rerun queues it again:
so the search space's points are built into the agent's config (its ``__post_init__`` range
checks, and those between fields such as ``batch_size <= n_steps``), and the env is made once
(by :mod:`safedrl.app.bind`, as the runs make it) to see that the agent fits its spaces and
that each controller the space deploys (a shield's backup, a residual's base) can be made there.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from safedrl.agents import AGENTS
from safedrl.config import apply_overrides
from safedrl.deployment import deployed_controllers
from safedrl.errors import UsageError
from safedrl.residual import residual_name, residual_problem
from safedrl.training import build_config

if TYPE_CHECKING:
    from studies.definition import Param, StudyDef

MAX_POINTS = 1024  # beyond this many corner points, each parameter is checked on its own


def check_runnable(defn: StudyDef) -> None:
    """A UsageError naming what cannot run: a point of the space, or the agent on the env.

    A grid runs every point, so each must build. A sampler draws points, so a combination
    that fails (``batch_size`` above a drawn ``n_steps``) is only refused when a value of the
    space builds with none of the others' corners: no draw with it could ever run."""
    base = build_config(defn.agent, defn.fixed)
    what = f"{defn.agent} config"
    controllers = set(deployed_controllers(base))
    # One config per residual the space deploys, to check it against the env's action space.
    by_residual = {residual_name(base): base}
    works: set[tuple[str, str]] = set()
    failed: list[tuple[dict[str, Any], UsageError]] = []
    for point in _points(defn.space):
        try:
            config = apply_overrides(base, point, what)
            envs_problem = AGENTS[defn.agent].envs_problem(config, defn.envs)
            if envs_problem:  # n_steps that the study's envs do not divide, say
                raise UsageError(envs_problem)
        except UsageError as exc:
            if defn.sampler == "grid":
                raise _at(defn, point, exc) from None
            failed.append((point, exc))
            continue
        works |= {(k, repr(v)) for k, v in point.items()}
        controllers.update(deployed_controllers(config))
        by_residual.setdefault(residual_name(config), config)
    for point, exc in failed:
        if any((k, repr(v)) not in works for k, v in point.items()) or not point:
            raise _at(defn, point, exc)
    _check_env(defn, controllers, list(by_residual.values()))


def _at(defn: StudyDef, point: dict[str, Any], exc: UsageError) -> UsageError:
    at = ", ".join(f"{k} = {v!r}" for k, v in point.items())
    return UsageError(f"study file {str(defn.path)!r}: at {at} in the search space: {exc}")


def _corners(p: Param) -> list[Any]:
    """The values of a parameter where a range check would fail first: each choice, or the
    ends of a range (the configs' checks are bounds, so the inside passes if both ends do)."""
    if p.values is not None:
        return list(p.values)
    return [p.low, p.high]


def _points(space: tuple[Param, ...]) -> Iterator[dict[str, Any]]:
    """Every combination of the parameters' corners (checks between fields need them
    together); for a space too large for that, each parameter's corners with the others at
    their first."""
    corners = {p.name: _corners(p) for p in space}
    size = 1
    for values in corners.values():
        size *= len(values)
    if size <= MAX_POINTS:
        for combo in itertools.product(*corners.values()):
            yield dict(zip(corners, combo, strict=True))
        return
    first = {name: values[0] for name, values in corners.items()}
    for name, values in corners.items():
        for v in values:
            yield {**first, name: v}


def _check_env(defn: StudyDef, controllers: set[str], configs: list[Any]) -> None:
    from envs import resolve_env_id
    from safedrl.app.bind import env_maker, make_controller

    try:
        env = env_maker(defn.env, defn.env_options, defn.imports)(defn.env)
    except UsageError as exc:
        raise UsageError(f"study file {str(defn.path)!r}: {exc}") from None
    except Exception as exc:  # a gymnasium id whose package is missing, a broken env …
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(
            exc).__name__
        raise UsageError(f"cannot make env {defn.env!r}: {first}") from None
    try:
        problem = AGENTS[defn.agent].unsupported(env.observation_space, env.action_space)
        for config in configs:
            problem = problem or residual_problem(config, env.action_space)
        if problem:
            raise UsageError(f"study file {str(defn.path)!r}: {problem} (env {defn.env})")
        env_id = resolve_env_id(defn.env, defn.imports)
        for name in sorted(controllers):
            try:  # the controller each of the trial's runs would make, with its default options
                make_controller(name, env_id, env.unwrapped)
            except UsageError as exc:
                raise UsageError(f"study file {str(defn.path)!r}: controller {name!r}: {exc}"
                                 ) from None
    finally:
        env.close()
