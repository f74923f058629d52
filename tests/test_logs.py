"""The service's own log lines under plain ``uvicorn service.app:app`` (real processes): its
events at INFO by default, one line each, EVAP_LOG_LEVEL and EVAP_LOG_FORMAT=json, and a
user's ``--log-config`` left in charge."""

from __future__ import annotations

import json
import re
import signal

import httpx
from conftest import start_server, wait_for

TEXT_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (DEBUG|INFO|WARNING|ERROR|CRITICAL) "
                       r"(evap(\.\w+)*): (.+)$")


def _sigterm(server) -> int:
    server.proc.send_signal(signal.SIGTERM)
    return server.proc.wait(60)


def test_text_lines_say_what_was_loaded_what_was_evicted_and_the_drain(tmp_path):
    # EVAP_MODELS as by default (the shipped models directory): its model's line is logged
    srv = start_server(tmp_path, EVAP_ZENOH="off", EVAP_IDLE_TIMEOUT_S="1", EVAP_MODELS="")
    try:
        r = httpx.post(srv.url + "/sessions", json={"backend": "ekf", "session_id": "idle-1"})
        assert r.status_code == 201, r.text
        wait_for(lambda: "evicted 1 idle sessions" in srv.log(), 30, "the eviction's line")
    finally:
        assert _sigterm(srv) in (0, -signal.SIGTERM)
    lines = [m for line in srv.log().splitlines() if (m := TEXT_LINE.match(line))]
    by = {(m[2], m[4]) for m in lines}
    assert ("evap.app", "plant classes served: evaporator, quadruple_tank (default evaporator)") \
        in by, srv.log()
    assert any(name == "evap.backends" and "quadruple_tank loaded from" in msg
               for name, msg in by), srv.log()
    assert any(name == "evap.app" and msg.startswith("state sqlite") for name, msg in by)
    assert ("evap.sessions", "evicted 1 idle sessions") in by
    assert ("evap.lifecycle", "signal SIGTERM: draining (EVAP_DRAIN_S=10)") in by
    assert any(name == "evap.lifecycle" and msg.startswith("drained in") for name, msg in by)
    # one line each: every line of an evap logger is a whole record
    evap_lines = [ln for ln in srv.log().splitlines() if " evap." in ln]
    assert len(evap_lines) == len(lines), srv.log()


def test_json_lines_at_the_level_asked_for(tmp_path):
    srv = start_server(tmp_path, EVAP_ZENOH="off", EVAP_LOG_FORMAT="json",
                       EVAP_LOG_LEVEL="WARNING", EVAP_STATE="off")
    assert _sigterm(srv) in (0, -signal.SIGTERM)
    records = [json.loads(line) for line in srv.log().splitlines() if line.strip()]
    assert records, "no lines"
    for rec in records:  # every line on stderr, uvicorn's too, is one object
        assert set(rec) >= {"time", "level", "logger", "message"}, rec
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", rec["time"]), rec
    evap = [r for r in records if r["logger"].startswith("evap.")]
    assert {"logger": "evap.app", "level": "WARNING",
            "message": "EVAP_STATE=off: sessions do not survive a restart"} in \
        [{k: r[k] for k in ("logger", "level", "message")} for r in evap]
    assert any(r["logger"] == "evap.backends" and "model file" in r["message"] for r in evap)
    assert all(r["level"] != "INFO" for r in evap), evap  # below EVAP_LOG_LEVEL: not written


def test_a_users_log_config_stays_in_charge(tmp_path):
    config = tmp_path / "logging.json"
    config.write_text(json.dumps({
        "version": 1, "disable_existing_loggers": False,
        "formatters": {"mine": {"format": "MINE %(levelname)s [%(name)s] %(message)s"}},
        "handlers": {"err": {"class": "logging.StreamHandler", "formatter": "mine",
                             "stream": "ext://sys.stderr"}},
        "root": {"level": "WARNING", "handlers": ["err"]}}))
    srv = start_server(tmp_path, uvicorn_args=["--log-config", str(config)], EVAP_ZENOH="off",
                       EVAP_STATE="off", EVAP_LOG_FORMAT="json")
    assert _sigterm(srv) in (0, -signal.SIGTERM)
    text = srv.log()
    assert "MINE WARNING [evap.app] EVAP_STATE=off: sessions do not survive a restart" in text
    assert "plant classes served" not in text  # INFO: below the user's root level
    assert '"logger"' not in text  # the user's formatter, not the service's JSON
