"""The dashboard's "Best Trial" as the best *safe* trial, or none.

optuna-dashboard picks a study's best trial by ``storage.get_best_trial``, which ignores
Optuna's constraints: it would crown an unsafe trial whose return is highest. This WSGI
wrapper rewrites the ``best_trials`` of every study-detail answer (``GET /api/studies/<id>``):
for one objective, the complete safe trial (every constraint ≤ 0, :func:`is_safe_trial`) with
the best value, or an empty list when none is safe, which the dashboard shows as no best
trial; for several objectives, the dashboard's Pareto front less its unsafe trials. Every
other request passes through untouched.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable
from typing import Any

from optuna.storages import BaseStorage
from optuna.trial import TrialState

from studies.objective import best_safe, is_safe_trial

STUDY_DETAIL = re.compile(r"^/api/studies/(\d+)/?$")

WSGIApp = Callable[[dict[str, Any], Callable[..., Any]], Iterable[bytes]]


def best_safe_number(storage: BaseStorage, study_id: int) -> int | None:
    """The number of the best complete safe trial of a one-objective study, or None."""
    best = best_safe(storage.get_all_trials(study_id, deepcopy=False,
                                            states=(TrialState.COMPLETE,)),
                     storage.get_study_directions(study_id)[0])
    return None if best is None else best.number


class SafeBestTrials:
    """``app`` (optuna-dashboard's WSGI application) with safe best trials (module doc)."""

    def __init__(self, app: WSGIApp, storage: BaseStorage):
        self.app, self.storage = app, storage

    def _call(self, environ: dict[str, Any]) -> tuple[str, list[tuple[str, str]], bytes]:
        """The wrapped app's answer as (status, headers, body), asked for no compression."""
        answer: dict[str, Any] = {}

        def start_response(status: str, headers: list[tuple[str, str]], exc_info=None):
            answer["status"], answer["headers"] = status, headers
            return lambda data: None

        environ = {k: v for k, v in environ.items() if k != "HTTP_ACCEPT_ENCODING"}
        chunks = self.app(environ, start_response)
        try:
            body = b"".join(chunks)
        finally:
            close = getattr(chunks, "close", None)
            if close is not None:
                close()
        return answer["status"], answer["headers"], body

    def _all_trials(self, environ: dict[str, Any]) -> list[dict[str, Any]]:
        """Every serialized trial of the study (an incremental poll carries only new ones)."""
        _, _, body = self._call({**environ, "QUERY_STRING": "after=0"})
        return json.loads(body).get("trials", [])

    def _safe_best(self, study_id: int, detail: dict[str, Any],
                   environ: dict[str, Any]) -> list[dict[str, Any]]:
        directions = self.storage.get_study_directions(study_id)
        if len(directions) > 1:  # the Pareto front, less its unsafe trials
            unsafe = {t.number for t in self.storage.get_all_trials(study_id, deepcopy=False)
                      if not is_safe_trial(t)}
            return [t for t in detail.get("best_trials", []) if t["number"] not in unsafe]
        number = best_safe_number(self.storage, study_id)
        if number is None:
            return []
        found = [t for t in detail.get("trials", []) if t.get("number") == number]
        if not found:  # an incremental poll: ask for every trial
            found = [t for t in self._all_trials(environ) if t.get("number") == number]
        return found[:1]

    def __call__(self, environ: dict[str, Any], start_response: Callable[..., Any]
                 ) -> Iterable[bytes]:
        match = STUDY_DETAIL.match(environ.get("PATH_INFO", ""))
        if match is None or environ.get("REQUEST_METHOD", "GET") != "GET":
            return self.app(environ, start_response)
        status, headers, body = self._call(environ)
        if status.startswith("200"):
            detail = json.loads(body)
            detail["best_trials"] = self._safe_best(int(match.group(1)), detail, environ)
            body = json.dumps(detail).encode()
            headers = [(k, v) for k, v in headers if k.lower() != "content-length"]
            headers.append(("Content-Length", str(len(body))))
        start_response(status, headers)
        return [body]


__all__ = ["SafeBestTrials", "best_safe_number"]
