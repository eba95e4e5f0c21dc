"""schemathesis against the live API with every check on: no server error, no answer
outside the OpenAPI document, no schema-valid request refused for a reason the document
does not give, no schema-violating one accepted, keys enforced.

The run is deterministic (a fixed seed, no example database) so that it cannot pass
once and fail the next time on the same code.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.live_service import Service

from .conftest import mesh_bytes
from .test_access import add_key

# Schema-valid requests the service refuses, for reasons JSON schema cannot state:
# a mesh's bytes that are no mesh (422) or too large to parse (413); a render whose
# width * height * (1 + shadows + ao) is above SVDAG_RENDER_MAX_RAYS (422); a cursor
# that is well-formed but was never handed out (422); rays whose origin and direction
# counts differ (422).
# Rays over the JSON limit are refused with 413, not 422.
CONFIG = """
hooks = "tests.service.schemathesis_hooks"
seed = {seed}

[generation]
database = "none"

[parameters]
"path.dag_id" = "{dag}"
"path.job_id" = "{dag}"

# DELETE gets a DAG of its own, so that the others stay there for the whole run.
[[operations]]
include-name = ["DELETE /dag/{{dag_id}}", "DELETE /jobs/{{job_id}}"]
parameters = {{ "path.dag_id" = "{spare}", "path.job_id" = "{spare}" }}

[[operations]]
include-path = "/build"
checks.positive_data_acceptance.expected-statuses = ["2XX", "401", "403", "413", "422", "429"]

[[operations]]
include-path = "/dag/{{dag_id}}/render.png"
checks.positive_data_acceptance.expected-statuses = [
    "2XX", "304", "401", "403", "404", "409", "422", "429",
]

[[operations]]
include-path = "/dags"
checks.positive_data_acceptance.expected-statuses = ["2XX", "401", "403", "422"]

[[operations]]
include-path = "/dag/{{dag_id}}/rays"
checks.positive_data_acceptance.expected-statuses = [
    "2XX", "401", "403", "404", "409", "413", "415", "422", "429",
]
# More rays than the document's maxItems is a 413, as the document says.
checks.negative_data_rejection.expected-statuses = [
    "400", "401", "403", "404", "405", "406", "409", "413", "415", "422", "428", "429",
]
"""


# A fixed seed by default; SVDAG_TEST_SCHEMATHESIS_SEED / _EXAMPLES explore further.
SEED = int(os.environ.get("SVDAG_TEST_SCHEMATHESIS_SEED", "20261218"))
EXAMPLES = os.environ.get("SVDAG_TEST_SCHEMATHESIS_EXAMPLES", "25")


def test_schemathesis_finds_nothing(tmp_path: Path) -> None:
    data = tmp_path / "data"
    admin = add_key(data, "admin", "--scopes", "admin")
    svc = Service(data, {"SVDAG_CHECK_UPLOAD_MAX_BYTES": "65536", "SVDAG_RENDER_MAX_SIZE": "256"})
    try:
        svc.start_api(workers=1)
        svc.http.headers["Authorization"] = f"Bearer {admin}"
        dag, spare = (
            svc.upload(mesh_bytes(name), name, depth=5).json()["id"]
            for name in ("suzanne.obj", "teapot.obj")
        )
        assert svc.wait_job(dag)["status"] == "done"
        assert svc.wait_job(spare)["status"] == "done"
        config = tmp_path / "schemathesis.toml"
        config.write_text(CONFIG.format(dag=dag, spare=spare, seed=SEED))
        run = subprocess.run(
            [
                sys.executable, "-m", "schemathesis.cli", "--config-file", str(config),
                "run", f"{svc.url}/openapi.json", "--checks", "all", "--max-examples", EXAMPLES,
                "--workers", "1", "--no-color", "-H", f"Authorization: Bearer {admin}",
            ],
            capture_output=True, text=True, timeout=900, cwd=Path(__file__).parents[2],
            env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])},
        )  # fmt: skip
        report = run.stdout + run.stderr
        (tmp_path / "schemathesis.log").write_text(report)
        generated = re.search(r"(\d+) generated", report)
        assert run.returncode == 0, report[-6000:]
        assert generated is not None, report[-6000:]
        print(f"schemathesis: {generated.group(1)} test cases, 0 failures")
    finally:
        svc.close()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-s"]))
