"""Cross-cutting messages: e-stop, query errors, run events and service status."""

from __future__ import annotations

import json
import time
from typing import Any, Literal

from pydantic import Field

from schemas.base import Header, Message, register

#: The largest plain-JSON e-stop accepted (bytes): ``{"engaged": true, "reason": "..."}`` with a
#: 512-character reason fits in well under 1 KiB.
MAX_PLAIN_JSON_BYTES = 4096
#: The header ``source`` of an e-stop that arrived as plain JSON.
PLAIN_JSON_SOURCE = "plain-json"


@register("harvest.EStop", 1)
class EStop(Message):
    """Engage (``engaged=True``) or clear the software e-stop. This is not a safety-rated stop:
    the arm needs a hardware e-stop as well.

    Besides the envelope, the e-stop key accepts a plain-JSON *engage* from any tool
    (``zenoh put -k harvest/<robot>/estop -v '{"engaged": true, "reason": "..."}'``): stopping
    must never need this project's codec. A plain-JSON *clear* is refused (see
    :meth:`from_plain_json`).
    """

    header: Header
    engaged: bool
    reason: str = Field("", max_length=512)

    @classmethod
    def from_plain_json(cls, data: bytes | bytearray | memoryview) -> "EStop":
        """An engage from ``{"engaged": true, "reason": "..."}``, stamped on arrival. Raises
        ValueError for anything else, a clear included: clearing releases the arm, and a JSON
        clear carries no stamp a freshness guard could check, so a recorded or forged one would
        release it; clears stay envelopes from an authenticated commander."""
        if len(data) > MAX_PLAIN_JSON_BYTES:
            raise ValueError(f"plain-JSON e-stop of {len(data)} bytes exceeds {MAX_PLAIN_JSON_BYTES}")
        try:
            body = json.loads(bytes(data))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"not JSON: {exc}") from None
        if not isinstance(body, dict) or set(body) - {"engaged", "reason"} or "engaged" not in body:
            raise ValueError('a plain-JSON e-stop is {"engaged": true, "reason": "..."} and nothing else')
        if body["engaged"] is not True:
            raise ValueError("a plain-JSON e-stop may only engage: clearing needs a harvest.EStop envelope "
                             "from the commander (a JSON clear has no stamp to check against replay)")
        reason = body.get("reason", "")
        if not isinstance(reason, str):
            raise ValueError("reason must be a string")
        return cls(header=Header(stamp_ns=time.time_ns(), source=PLAIN_JSON_SOURCE), engaged=True,
                   reason=reason[:512])


@register("harvest.ErrorReply", 1)
class ErrorReply(Message):
    """What a queryable answers instead of a result when the request cannot be served."""

    code: Literal["bad_request", "refused", "internal", "busy", "estop"] = "bad_request"
    message: str = Field("", max_length=4096)


Score = Literal[0, 1, 2]


@register("harvest.RunEvent", 1)
class RunEvent(Message):
    """One step of a harvest run as it happens. ``score`` is the task-based score
    (2 Complete, 1 Partial, 0 Unsatisfactory) when the step is a scored sub-task; a step the cell
    could not perform (re-centre with no in-palm camera) is ``not_performed`` with no score."""

    header: Header
    run_id: str
    target_id: str = ""
    step: str
    outcome: Literal["started", "complete", "partial", "failed", "not_performed", "skipped", "aborted", "info"]
    score: Score | None = None
    detail: str = Field("", max_length=4096)
    data: dict[str, Any] = Field(default_factory=dict)
