"""Every endpoint against generated input (schemathesis, from the app's OpenAPI schema):
whatever arrives, the service answers with a 4xx naming the problem, never a 5xx.

Runs against the real app (uvicorn on loopback) with the test fake of the bench client, with
the token and the control lease, so mutating endpoints are exercised too.
"""

from __future__ import annotations

from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from test_service_fakebench import FakeBench  # noqa: E402
from test_service_support import TOKEN, controller, running_service  # noqa: E402

from service.app import create_app  # noqa: E402
from service.config import ServiceConfig  # noqa: E402

_doc_app = create_app(ServiceConfig(data_dir=Path("unused"), token=TOKEN), lambda cfg: None)
schema = schemathesis.openapi.from_dict(_doc_app.openapi())


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    d = tmp_path_factory.mktemp("schema")
    with running_service(d, lambda cfg: FakeBench(cfg.data_dir, speed=50.0)) as (base, app):
        c = controller(base)
        yield base, dict(c.headers)


@schema.parametrize()
@settings(max_examples=5, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_no_server_errors(case, served):
    base, headers = served
    h = {k: v for k, v in headers.items() if k.lower() in ("authorization", "x-bench-lease")}
    resp = case.call(base_url=base, headers=h, timeout=20)
    assert resp.status_code < 500, (case.method, case.path, resp.status_code, resp.text[:300])
    if resp.status_code == 422:
        body = resp.json()
        assert body.get("detail"), body
