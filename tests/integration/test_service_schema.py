"""Every endpoint against generated input (schemathesis, from the app's OpenAPI schema):
whatever arrives, the service answers with a 4xx naming the problem, never a 5xx, and a 2xx
body matches the response model the schema declares (the queue and history bodies are joined
by hand from cached encodings: this checks them against the models).

Runs against the real app (uvicorn on loopback) with the test fake of the bench client, with
the token and a fresh control lease per case (a generated ``DELETE /api/control`` releases
the lock, after which every command would only test the 423), so mutating endpoints are
exercised too. ``BRAKEBENCH_SCHEMA_EXAMPLES`` examples per operation (default 6, kept small
for CI); ``BRAKEBENCH_SCHEMA_NEGATIVE=1`` adds schema-violating input (much slower to
generate; the hand-written table is test_service_badinput.py). Locally, before this was
committed: 40 examples per operation in both modes, no failure after the fixes it prompted.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from brakebench.service.app import create_app  # noqa: E402
from brakebench.service.config import ServiceConfig  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
)
from support.fakebench import FakeBench  # noqa: E402
from support.service import TOKEN, controller, running_service  # noqa: E402

_doc_app = create_app(ServiceConfig(data_dir=Path("unused"), token=TOKEN), lambda cfg: None)
schema = schemathesis.openapi.from_dict(_doc_app.openapi())
EXAMPLES = int(os.environ.get("BRAKEBENCH_SCHEMA_EXAMPLES", "6"))
if os.environ.get("BRAKEBENCH_SCHEMA_NEGATIVE"):  # ~4x slower to generate: not in CI
    schema.config.generation.update(modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    d = tmp_path_factory.mktemp("schema")
    with running_service(d, lambda cfg: FakeBench(cfg.data_dir, speed=50.0)) as (base, app):
        c = controller(base)
        c.post("/api/walls", json={"point_m": [0.3, 0.0], "normal": [-1, 0],
                                   "stiffness_n_per_m": 1e4}).raise_for_status()
        for i in range(3):  # a queue to list, and records for the history
            c.post("/api/experiments", json={"name": f"e{i}", "duration_s": 0.2})
        yield base, c


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_no_server_errors(case, served):
    base, c = served
    lease = c.post("/api/control", json={"client": "schema", "force": True}).json()["lease"]
    resp = case.call_and_validate(
        base_url=base, headers={**AUTH, "X-Bench-Lease": lease}, timeout=20,
        checks=[not_a_server_error, response_schema_conformance, content_type_conformance])
    if resp.status_code == 422:
        body = resp.json()
        assert body.get("detail") and body.get("field"), body
