"""The OpenAPI document matches what the service does: a bounded schemathesis run, in process.

Every operation of ``/openapi.json`` is called with requests schemathesis draws from the document
(its explicit examples, its coverage scenarios: boundary and invalid values, missing parameters and
methods the path does not have, and a few fuzzed ones, valid and invalid) against an app on a
temporary data directory, and each answer is checked against the document: no 5xx, a documented
status code, content type, headers and body; invalid input rejected with a 4xx, valid input not
rejected (a 404 or 409 for a job id that does not exist is not a rejection); a method the path
lacks answered 405 with `Allow`, and `OPTIONS` naming exactly the documented methods.

A failure prints the request as a curl command line. The draw is derandomized: a run is the same
run every time (a new failure comes from a changed app or document, not from luck).
"""
from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis import checks as st
from schemathesis.python import asgi

from service.main import create_app
from service.settings import Settings

pytestmark = pytest.mark.slow

#: Examples per operation drawn at random (hypothesis); the coverage scenarios come on top of these.
MAX_EXAMPLES = 10

# The upload's coverage scenarios (~400: every boundary and wrong type of 16 parameters, in the query
# and again as form fields) cost ~15 s more on 2 busy cores, most of it schemathesis building them;
# those parameters are the ones /v1/capabilities and test_api.py check, and the methods the path lacks
# are tried by GET /v1/reconstructions's scenarios (same path). The upload gets examples and fuzzing.
CONFIG = schemathesis.Config.from_str("""
[[operations]]
include-name = "POST /v1/reconstructions"
phases.coverage.enabled = false
""")

#: The document the app serves at /openapi.json. Generating it needs no running app (no lifespan),
#: so collecting this file starts nothing. /metrics is in it (text/plain, no body schema) and
#: conforms; the web page is a StaticFiles mount, outside the document, so it is not called here.
schema = schemathesis.openapi.from_dict(create_app(Settings()).openapi(), config=CONFIG)

CHECKS = [st.not_a_server_error, st.status_code_conformance, st.content_type_conformance,
          st.response_headers_conformance, st.response_schema_conformance, st.negative_data_rejection,
          st.positive_data_acceptance, st.missing_required_header, st.unsupported_method,
          st.allow_header_conformance]


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    """An in-process client of an app on a temporary data directory, its lifespan (supervisor) running.

    The limits are small, so that an upload is refused before a job is queued (a queued job runs the
    real library in a worker process; one of at most 2 points would fail at once, in the normals) and
    a render is tiny. "fork": the helper process that parses uploads starts at once (from a fresh
    forkserver it took ~15 s on 2 busy cores, most of this file's time).
    """
    root = tmp_path_factory.mktemp("schemathesis")
    s = Settings(data_dir=root / "data", samples_dir=root / "samples", workers=1, sweep_interval_s=3600.0,
                 start_method="fork", max_upload_bytes=4096, max_points=2, max_render_pixels=64 * 64)
    app = create_app(s)
    try:
        with asgi.get_client(app) as client:  # starts the lifespan; it runs until shutdown_lifespans()
            yield client
    finally:
        asgi.shutdown_lifespans()


@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large])
def test_openapi_conformance(case, api):
    checks = CHECKS
    if case.operation.method.upper() == "POST":
        # A schema-valid upload is a string of random bytes: not a cloud, so it is rightly refused
        # (415 for a format the name implies, 422 malformed, 413 over the limits). The document
        # cannot say which bytes make a cloud; the other checks still apply.
        checks = [c for c in CHECKS if c is not st.positive_data_acceptance]
    # A generous timeout: the first upload waits for the helper process that parses clouds.
    case.call_and_validate(session=api, base_url="http://testserver", checks=checks, timeout=60)
