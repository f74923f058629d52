"""Request and response bodies of the REST API (pydantic), shared with the Zenoh bridge.

Numbers are parsed strictly: JSON numbers only (no strings, no booleans), finite (``NaN``,
``Infinity`` and overflowing literals such as ``1e400`` are rejected), so a bad sample is a 422
naming the field and never reaches a filter.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from service.settings import BackendName

FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Vec2 = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]
Vec1 = Annotated[list[FiniteFloat], Field(min_length=1, max_length=1)]
# Session ids become Zenoh key segments (evap/<id>/x_hat): no '/', '*', '$', '?', '#'.
SessionId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-]{1,64}$")]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SessionCreate(_Body):
    backend: BackendName | None = Field(None, description="default: EVAP_DEFAULT_BACKEND")
    params: dict[str, FiniteFloat] | None = Field(
        None, description="any subset of the 19 plant parameters (EKF backends); default nominal"
    )
    session_id: SessionId | None = Field(None, description="default: a new uuid4")


class Sample(_Body):
    """One sample: input ``u = (P100 [kPa], F200 [kg/min])`` and measurement ``y = (P2 [kPa],)``."""

    u: Vec2
    y: Vec1


class SampleBatch(_Body):
    samples: Annotated[list[Sample], Field(min_length=1)]


class EstimateOut(BaseModel):
    """``x_hat[k|k] = (X2 [%], P2 [kPa])`` and its standard deviation, same units."""

    k: int
    x_hat: list[float]
    x_std: list[float]


class EstimatesOut(BaseModel):
    estimates: list[EstimateOut]


class SessionOut(BaseModel):
    session_id: str
    backend: str
    params: dict[str, float] | None = Field(None, description="plant parameters (EKF backends)")
    n_ctx: int | None = Field(None, description="context length (meta_filter)")
    k: int = Field(description="index of the last applied sample; -1 before the first")


class SessionInfo(SessionOut):
    created_at: float = Field(description="Unix time [s]")
    last_seen_at: float = Field(description="Unix time [s] of creation or the last sample")
    pending: int = Field(description="samples queued, not yet applied")
    estimate: EstimateOut | None = Field(None, description="the last estimate")


class SessionList(BaseModel):
    sessions: list[str]
