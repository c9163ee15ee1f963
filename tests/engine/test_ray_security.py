"""The recipe's Ray cluster stays private: token authentication on, servers on loopback.

Each test drives real Ray processes started the way a user's job starts them, from an environment
without any ``RAY_*`` variable, and checks what the kernel and Ray's own servers say.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from listening import assert_loopback_or_documented, readme_components, watch_job

ROOT = Path(__file__).resolve().parents[2]

# A job that starts the recipe's private cluster, prints its GCS address and waits for stdin to close.
JOB = textwrap.dedent("""
    import sys
    from recipe.fire_vla.engine.workers.cluster import init_ray
    init_ray(num_cpus=1, object_store_mb=80)
    import ray
    print(ray.get_runtime_context().gcs_address, flush=True)
    sys.stdin.read()
""")
STRANGER = "import sys, ray; ray.init(address=sys.argv[1]); print('CONNECTED', flush=True)"
JOINER = textwrap.dedent("""
    import sys
    from recipe.fire_vla.engine.workers.cluster import init_ray
    init_ray(num_cpus=1, address=sys.argv[1])
    import ray
    print('CONNECTED', ray.cluster_resources()['CPU'], flush=True)
""")


def clean_env(**extra) -> dict:
    """The user's environment less every RAY_* variable (a fresh machine has none)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    return {**env, "PYTHONPATH": str(ROOT), **extra}


@pytest.fixture(scope="module")
def private_cluster():
    job = subprocess.Popen(
        [sys.executable, "-c", JOB],
        cwd=ROOT,
        env=clean_env(),
        text=True,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    address = job.stdout.readline().strip()
    if not address:
        job.kill()
        pytest.fail(f"the job did not start Ray: {job.stderr.read()[-2000:]}")
    yield address
    job.stdin.close()
    job.wait(timeout=60)


def _connect(code: str, address: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code, address], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )


def test_private_cluster_is_on_loopback(private_cluster):
    assert private_cluster.startswith("127.0.0.1:")


@pytest.mark.parametrize("value", ["gcs", "auto"])
def test_ray_address_in_the_environment_does_not_redirect_the_private_cluster(private_cluster, value):
    """With RAY_ADDRESS naming a running cluster (or "auto" while one runs), the job still starts its
    own private cluster, and says so in one line."""
    address = private_cluster if value == "gcs" else "auto"
    job = subprocess.run(
        [sys.executable, "-c", JOB],
        cwd=ROOT,
        env=clean_env(RAY_ADDRESS=address),
        input="",
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert job.returncode == 0, job.stderr[-2000:]
    notice, own = job.stdout.strip().splitlines()[-2:]
    assert notice == (
        f"RAY_ADDRESS={address} ignored: this job starts its own private Ray cluster "
        "(trainer.ray_address=... joins a running one)"
    )
    assert own.startswith("127.0.0.1:") and own != private_cluster


@pytest.mark.parametrize("who", ["no token", "wrong token", "client auth disabled"])
def test_a_driver_without_the_token_is_refused(private_cluster, tmp_path, who):
    home = tmp_path / "stranger"  # another user's home: Ray's default token file is not there
    (home / ".ray").mkdir(parents=True)
    extra = {"HOME": str(home)}
    if who == "wrong token":
        (home / ".ray" / "auth_token").write_text("0" * 64)
    if who == "client auth disabled":  # the client opts out; the cluster must still refuse it
        extra["RAY_AUTH_MODE"] = "disabled"
    # Local-only like a driver on this machine: Ray would otherwise rewrite 127.0.0.1 to the external
    # address, where the private cluster does not listen (see the next test).
    result = _connect(STRANGER, private_cluster, clean_env(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", **extra))
    assert result.returncode != 0 and "CONNECTED" not in result.stdout
    assert "AuthenticationError" in result.stderr, result.stderr[-2000:]
    if who != "no token":  # refused by the cluster's servers, not only by the client's own check
        assert "InvalidAuthToken" in result.stderr, result.stderr[-2000:]


def _external_address() -> str | None:
    """The address this machine's outbound traffic uses (a UDP connect sends nothing)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.1", 9))
            address = probe.getsockname()[0]
        except OSError:
            return None
    return None if ipaddress.ip_address(address).is_loopback else address


def test_the_gcs_port_is_closed_on_the_external_address(private_cluster):
    external = _external_address()
    if external is None:
        pytest.skip("this machine has no non-loopback address")
    port = int(private_cluster.rsplit(":", 1)[1])
    with socket.socket() as client:
        client.settimeout(5)
        assert client.connect_ex((external, port)) != 0, f"GCS reachable at {external}:{port}"


def test_the_users_own_driver_joins_with_ray_address(private_cluster):
    # A second driver on the node of a loopback cluster must be local-only too (docs/security.md, "Ray and security").
    result = _connect(JOINER, private_cluster, clean_env(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0"))
    assert result.returncode == 0, result.stderr[-2000:]
    assert "CONNECTED 1.0" in result.stdout


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc")
def test_a_smoke_jobs_listening_sockets_are_loopback_or_named_in_readme(tmp_path):
    assert {"driver", "gcs_server", "raylet", "worker", "runtime-env agent"} <= set(readme_components())
    cmd = [
        sys.executable,
        "-m",
        "recipe.fire_vla",
        "preset=smoke",
        "algorithm=grpo",
        "trainer.updates=1",
        f"run_dir={tmp_path / 'run'}",
    ]
    returncode, log, seen = watch_job(cmd, clean_env())
    assert returncode == 0, log[-3000:]
    assert_loopback_or_documented(seen)


def test_ci_and_make_export_no_ray_variables():
    for path in (ROOT / ".ci" / "run", ROOT / "Makefile"):
        assert "RAY_" not in path.read_text(), f"{path} sets a Ray variable"
