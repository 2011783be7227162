"""schemathesis against a live console: every check on, a fixed seed and a bounded budget, with
and without the token. Any finding fails the test, and so does a run that never reached the
stage (every command refused) or a server that logged a traceback.

The settings where a schema-valid request may still be refused (the soft limits, relations
between limits) are in tests/api/schemathesis.toml, each with its reason.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.api.conftest import Server, get_state

CONFIG = Path(__file__).with_name("schemathesis.toml")
SEED = 20261215
# Per operation, in the fuzzing and stateful phases (the coverage phase's cases come from the
# schema alone: about 1,700 in 11 s). With the token on an idle 2-core VM: 20 gave 2,741
# requests in 28 s, 60 gave 4,589 in 50 s; the 20 slowest of the suite were these three.
EXAMPLES = 20
# Without the header every request is refused (401) whatever its body: the coverage phase's
# cases and a few per operation show that; more would only repeat the refusal (16 s, not 35).
REFUSED_EXAMPLES = 5
# A bound on a run, not a figure: beside the parallel suite a run took 173 s (80 s alone).
RUN_LIMIT_S = 360
SUMMARY = re.compile(r"(\d+) generated, (\d+) passed")
TOKEN = "fuzz-token"


def _schemathesis(
    server: Server, *headers: str, tmp: Path, exclude: tuple[str, ...], examples: int
) -> tuple[int, str]:
    args = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(CONFIG), "run"]
    for name in exclude:
        args += ["--exclude-name", name]
    args += [f"{server.base_url}/openapi.json", "--checks", "all", "--seed", str(SEED)]
    args += ["--max-examples", str(examples), "--workers", "1", "--no-color"]
    args += ["--generation-database", "none", "--report-dir", str(tmp)]
    for header in headers:
        args += ["--header", header]
    done = subprocess.run(
        args, capture_output=True, text=True, timeout=RUN_LIMIT_S, cwd=tmp, check=False
    )
    return done.returncode, done.stdout + done.stderr


# With E-STOP and fault injection in the mix, nearly every command meets a latched stage; the
# run with the token leaves them out (the others fuzz them) so that its moves reach the loop.
LATCHING = ("POST /api/v1/estop", "POST /api/v1/sim/faults")


@pytest.mark.timeout(RUN_LIMIT_S + 60)
@pytest.mark.parametrize(
    ("token", "send_token", "exclude"),
    [(None, False, ()), (TOKEN, True, LATCHING), (TOKEN, False, ())],
    ids=["no token", "token", "token server, no header"],
)
def test_schemathesis_finds_nothing(
    start_server: Callable[..., Server],
    tmp_path: Path,
    token: str | None,
    send_token: bool,
    exclude: tuple[str, ...],
) -> None:
    server = start_server(tmp_path / "data", "--no-viser", *(("--token", token) if token else ()))
    headers = [f"Authorization: Bearer {token}"] if send_token else []
    lease = ""
    if token is None or send_token:
        # The fuzzer holds the lease, so that its commands reach the stage, not only the 409.
        with server.client("schemathesis", **dict(h.split(": ", 1) for h in headers)) as client:
            lease = client.post("/lease").json()["lease_token"]
        headers.append(f"X-Lease-Token: {lease}")
    examples = EXAMPLES if token is None or send_token else REFUSED_EXAMPLES
    status, output = _schemathesis(
        server, *headers, tmp=tmp_path, exclude=exclude, examples=examples
    )
    summary = SUMMARY.search(output)
    assert status == 0 and summary is not None, output[-6000:]
    generated, passed = map(int, summary.groups())
    assert generated >= 2000 and passed == generated, summary.group(0)

    assert server.running, server.log()
    assert "Traceback" not in "".join(server.stderr), "".join(server.stderr)[-4000:]
    auth = {"Authorization": f"Bearer {token}"} if token else {}
    with server.client(**auth) as client:
        assert get_state(client)["mode"] in (
            "idle",
            "holding",
            "rough",
            "precision",
            "stopping",
            "commissioning",
            "fault",
            "estop",
        )
    audit = server.audit()
    if exclude:
        assert any(e["command"] == "move" and e["result"] == "accepted" for e in audit)
    elif lease:
        assert any(e["command"] == "estop" and e["result"] == "accepted" for e in audit)
    else:
        changed = [e for e in server.audit() if e["client"] != "server"]
        assert not changed, f"requests without the token did something: {changed[:5]}"
