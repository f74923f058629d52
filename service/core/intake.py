"""The gate of every intake path that a drain closes (SPEC 8): while the service drains
before it stops, REST sample posts and session creation answer 503 with ``Retry-After``
(the REST routes and the ASGI fast path check it); what is queued is still applied."""

from __future__ import annotations

from service.core.errors import ShuttingDownError


class DrainingError(ShuttingDownError):
    """The service is draining (SIGTERM): no new samples or sessions; come back after
    ``Retry-After`` seconds (here, or at another replica)."""

    def __init__(self, detail: str, retry_after_s: int):
        super().__init__(detail)
        self.headers = {"Retry-After": str(retry_after_s)}


class Intake:
    def __init__(self):
        self.retry_after: int | None = None  # set while draining

    def close(self, retry_after_s: int) -> None:
        """From now on :meth:`check` refuses, asking to come back after ``retry_after_s``."""
        self.retry_after = max(1, int(retry_after_s))

    def check(self) -> None:
        """Raises :class:`DrainingError` while draining."""
        if self.retry_after is not None:
            raise DrainingError("the service is draining before it stops: samples and new "
                                f"sessions are refused; retry in {self.retry_after} s",
                                self.retry_after)
