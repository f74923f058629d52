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
# A sample's vectors have its session's class's lengths: checked against the session
# (service.core.sessions.check_lengths), bounded here.
MAX_VECTOR = 64
Vector = Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_VECTOR)]
PlantName = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,63}$")]
# Session ids become Zenoh key segments (evap/<id>/x_hat): no '/', '*', '$', '?', '#'.
SessionId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.\-]{1,64}$")]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SessionCreate(_Body):
    plant: PlantName | None = Field(
        None, description="the plant class (GET /plants); default: EVAP_DEFAULT_PLANT")
    backend: BackendName | None = Field(None, description="default: EVAP_DEFAULT_BACKEND")
    params: dict[str, FiniteFloat] | None = Field(
        None, description="any subset of the class's parameters (EKF backends; the "
        "evaporator's 19); default nominal")
    session_id: SessionId | None = Field(
        None, description="default: a new uuid4 hex; with access keys the id is "
        "'<tenant>.<session_id>' (the answer says it)")


_PLANT_TAG = ("Zenoh: the plant class of the session an unknown session's first sample "
              "creates; if given for a session that exists, it must be the session's")
_BACKEND_TAG = ("Zenoh: the backend of the session an unknown session's first sample "
                "creates; if given for a session that exists, it must be the session's")


class Sample(_Body):
    """One sample of the session's class: inputs ``u`` and measured outputs ``y``, the
    class's lengths and units (the evaporator: ``u = (P100 [kPa], F200 [kg/min])``, ``y =
    (P2 [kPa],)``)."""

    u: Vector
    y: Vector
    plant: PlantName | None = Field(None, description=_PLANT_TAG)
    backend: BackendName | None = Field(None, description=_BACKEND_TAG)


class SampleBatch(_Body):
    samples: Annotated[list[Sample], Field(min_length=1)]
    plant: PlantName | None = Field(None, description=_PLANT_TAG)
    backend: BackendName | None = Field(None, description=_BACKEND_TAG)


class EstimateOut(BaseModel):
    """``x_hat[k|k]``, the class's states (the evaporator: ``(X2 [%], P2 [kPa])``), and
    ``x_std``: one standard deviation of each, same units."""

    k: int
    x_hat: list[float]
    x_std: list[float]
    in_support: bool | None = Field(
        None, description="meta_filter only: the sample's input u lies in the range the model "
                          "was trained on (bounds inclusive); false: the estimate extrapolates")


class EstimatesOut(BaseModel):
    estimates: list[EstimateOut]


class SessionOut(BaseModel):
    session_id: str
    plant: str = Field(description="its plant class (GET /plants)")
    backend: str
    params: dict[str, float] | None = Field(None, description="plant parameters (EKF backends)")
    n_ctx: int | None = Field(None, description="context length (meta_filter)")
    k: int = Field(description="index of the last applied sample; -1 before the first")


class InputSupportOut(BaseModel):
    u_low: list[float]
    u_high: list[float]
    source: str = Field(description="'model' (its meta.json) or 'default' (the class's input "
                                    "band, u_s +/- u_amplitude)")


class ModelOut(BaseModel):
    digest: str = Field(description="sha256 of the model file")
    path: str
    training: dict = Field(description="a summary of its meta.json's training record")


class RestoredOut(BaseModel):
    at_k: int
    snapshot_at: float = Field(description="Unix time [s] the state was snapshotted")
    restored_at: float = Field(description="Unix time [s] it was restored")
    clean: bool = Field(description="the previous process stopped cleanly (nothing lost); "
                                    "false: samples after at_k were lost (see evap/<id>/error)")


class SessionInfo(SessionOut):
    created_at: float = Field(description="Unix time [s]")
    last_seen_at: float = Field(description="Unix time [s] of creation or the last sample")
    pending: int = Field(description="samples queued, not yet applied")
    estimate: EstimateOut | None = Field(None, description="the last estimate")
    input_support: InputSupportOut | None = Field(
        None, description="meta_filter: the input range the model was trained on")
    n_outside_support: int | None = Field(
        None, description="meta_filter: samples applied whose input lay outside that range")
    model: ModelOut | None = Field(None, description="meta_filter: the model answering it")
    restored_at_k: int | None = Field(
        None, description="restored from a snapshot at start: the k it was restored at")
    restored: RestoredOut | None = Field(None, description="how it was restored, if it was")


class SessionList(BaseModel):
    sessions: list[str]


class SessionSummary(BaseModel):
    """One row of the dashboard's session list."""

    session_id: str
    plant: str
    backend: str
    k: int
    samples_per_s: float = Field(description="samples received per second over the last 10 s")
    estimate: EstimateOut | None = Field(None, description="the last estimate")
    n_outside_support: int | None = Field(
        None, description="meta_filter: samples applied whose input lay outside the support")


class SessionPage(BaseModel):
    total: int = Field(description="open sessions (the caller's; an admin's: all)")
    matched: int = Field(description="sessions that match the filter")
    offset: int
    limit: int
    sessions: list[SessionSummary]


class History(BaseModel):
    """The session's ring buffer, oldest first: sample ``k0 + i`` is row i."""

    k0: int
    u: list[list[float]]
    y: list[list[float]]
    x_hat: list[list[float]]
    x_std: list[list[float]]
    in_support: list[bool] | None = Field(None, description="meta_filter only")


class SessionViewInfo(SessionInfo):
    samples_per_s: float


class SessionView(BaseModel):
    """What the dashboard's session page draws; an unknown session is ``found: false``."""

    found: bool
    detail: str | None = None
    session: SessionViewInfo | None = None
    history: History | None = None


class Variable(BaseModel):
    name: str
    unit: str
    low: float | None = Field(description="the physical range is low < v <= high (None: open)")
    high: float | None


class ParamOut(BaseModel):
    nominal: float
    spread: float = Field(description="each instance: nominal * (1 + spread * U[-1, 1])")


class InputBand(BaseModel):
    u_low: list[float]
    u_high: list[float]


class PlantOut(BaseModel):
    """A plant class the service serves."""

    name: str
    description: str
    fingerprint: str = Field(description="hash of its declaration: a model names the one it "
                                         "was trained on")
    Ts: float = Field(description="sampling time [s]")
    states: list[Variable]
    inputs: list[Variable]
    outputs: list[Variable]
    params: dict[str, ParamOut]
    input_band: InputBand = Field(description="u_s +/- u_amplitude: the inputs its models are "
                                              "trained on")
    x_s: list[float]
    u_s: list[float]
    default: bool = Field(description="sessions created without a plant get this class")
    backends: list[str] = Field(description="the backends serving it (meta_filter only where "
                                            "its model is loaded)")
    model: ModelOut | None = Field(None, description="its meta-filter model, if loaded")
    model_error: str | None = Field(None, description="why it has none")


class PlantList(BaseModel):
    plants: list[PlantOut]
