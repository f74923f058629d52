"""The baseline of ``benchmarks.load``: a trivial FastAPI endpoint that parses a sample body
and answers a constant estimate, so the service's figures can be read against what
uvicorn + FastAPI alone give on the same machine at the same moment."""

from __future__ import annotations

from fastapi import FastAPI

from service.wire.schemas import Sample

app = FastAPI()


@app.post("/sessions/{session_id}/samples")
async def post(session_id: str, body: Sample) -> dict:
    return {"k": 0, "x_hat": [25.0, 49.743], "x_std": [1.0, 1.0]}
