"""soc's own Dask LocalCluster accepts only soc (soc_cli/executors.py, DaskExecutor): TLS with
mutual authentication on credentials made in memory for it, so a client without them — or with
credentials of its own — cannot connect; nothing served over HTTP; a private scratch directory,
removed at close. For a cluster of the user's (``executor.address``): the ``executor.tls`` files
checked (one line, exit 2) and a warning for plain TCP to another host.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import urllib.error
import urllib.request
from pathlib import Path

import pytest
import yaml

from soc_cli import executors
from soc_cli.config import config_from_dict
from soc_cli.errors import ConfigError
from soc_cli.executors import DaskExecutor, open_executor, plain_to_another_host
from soc_cli.models import build_model
from tests.clirun import invoke, stderr_of, write_yaml

ROOT = Path(__file__).resolve().parents[1]

try:
    import distributed
except ImportError:     # the optional extra
    distributed = None
needs_dask = pytest.mark.skipif(distributed is None, reason="needs the optional extra soc_cli[dask]")

# An outsider on this machine: without credentials, then with TLS credentials of its own.
OUTSIDER = r"""
import sys, distributed
from distributed.security import Security
address = sys.argv[1]
for name, security in (("none", None), ("its-own", Security.temporary())):
    try:
        client = distributed.Client(address, timeout=3, security=security)
    except BaseException as err:
        print(name, "refused", type(err).__name__, flush=True)
    else:
        print(name, "CONNECTED", client.submit(sum, [1, 2]).result(), flush=True)
"""

SMALL = yaml.safe_load((ROOT / "configs" / "heat1d_smoke.yaml").read_text())


@pytest.fixture(scope="module")
def soc_cluster():
    """A DaskExecutor's LocalCluster (2 workers), started; the executor."""
    if distributed is None:
        pytest.skip("needs the optional extra soc_cli[dask]")
    model = build_model({"name": "heat1d", "params": {"n": 10}})
    ex = open_executor(config_from_dict({"executor": {"kind": "dask", "workers": 2}}).executor, model)
    ex._connect()
    yield ex
    ex.close()


@needs_dask
def test_only_soc_can_connect_to_its_cluster(soc_cluster):
    """The scheduler speaks TLS only; another process's client is refused with no credentials
    and with a certificate of its own (not signed by soc's in-memory CA), while soc's own client
    runs tasks on the same cluster."""
    address = soc_cluster._cluster.scheduler_address
    assert address.startswith("tls://127.0.0.1:"), address
    outsider = subprocess.run([sys.executable, "-c", OUTSIDER, address], capture_output=True, text=True, timeout=60)
    lines = outsider.stdout.split("\n")
    assert [line.split()[:2] for line in lines if line] == [["none", "refused"], ["its-own", "refused"]], \
        outsider.stdout + outsider.stderr
    plain = subprocess.run([sys.executable, "-c", OUTSIDER, address.replace("tls://", "tcp://")],
                           capture_output=True, text=True, timeout=60)
    assert "CONNECTED" not in plain.stdout and plain.stdout.count("refused") == 2, plain.stdout + plain.stderr
    assert soc_cluster._client.submit(sum, [1, 2]).result() == 3
    workers = soc_cluster._client.scheduler_info()["workers"]
    assert len(workers) == 2 and all(w.startswith("tls://127.0.0.1:") for w in workers), workers


@needs_dask
def test_the_cluster_serves_nothing_over_http(soc_cluster):
    """No dashboard, no routes: the scheduler's HTTP port answers 404 to what Dask serves by default."""
    port = soc_cluster._cluster.scheduler.http_server.port
    for route in ("/health", "/info/main/workers.html", "/json/counts.json", "/metrics"):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"http://127.0.0.1:{port}{route}", timeout=5)
        assert err.value.code == 404, route


@needs_dask
def test_the_scratch_directory_is_private_and_removed_at_close(tmp_path, monkeypatch):
    """The workers' local directory is inside a 0700 soc-dask-* directory of the temporary
    directory (not Dask's shared dask-scratch-space there), gone after close."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    model = build_model({"name": "heat1d", "params": {"n": 10}})
    ex = open_executor(config_from_dict({"executor": {"kind": "dask", "workers": 1}}).executor, model)
    try:
        client = ex._connect()
        scratch = Path(ex._scratch.path)
        assert scratch.parent == tmp_path and scratch.name.startswith("soc-dask-")
        assert scratch.stat().st_mode & 0o777 == 0o700
        dirs = list(client.run(lambda dask_worker: dask_worker.local_directory).values())
        assert dirs and all(Path(d).is_relative_to(scratch) for d in dirs), dirs
        assert not (tmp_path / "dask-scratch-space").exists()
    finally:
        ex.close(abort=True)
    assert not scratch.exists()
    assert [p.name for p in tmp_path.iterdir()] == []


@needs_dask
def test_without_cryptography_the_local_cluster_is_one_line(monkeypatch):
    real = executors._found
    monkeypatch.setattr(executors, "_found", lambda module: module != "cryptography" and real(module))
    section = config_from_dict({"executor": {"kind": "dask"}}).executor
    with pytest.raises(ConfigError, match=r"needs the package cryptography: pip install 'soc_cli\[dask\]'"):
        executors.check_executor(section)
    # a cluster of the user's needs no certificate of soc's making
    executors.check_executor(config_from_dict({"executor": {"kind": "dask", "address": "tls://h:1"}}).executor)


# -- executor.tls and executor.address ------------------------------------------------------------


@pytest.mark.parametrize("tls, address, message", [
    ({"ca_file": "ca.pem", "cert": "me.pem"}, None,
     "executor.tls: only with a tls:// executor.address (soc's own LocalCluster makes its own credentials)"),
    ({"ca_file": "ca.pem", "cert": "me.pem"}, "tcp://10.1.2.3:8786",
     "executor.tls: only with a tls:// executor.address"),
    ({"cert": "me.pem"}, "tls://10.1.2.3:8786", "executor.tls.ca_file: required key is missing"),
    ({"ca_file": "ca.pem", "cert": "me.pem", "keyfile": "k.pem"}, "tls://10.1.2.3:8786",
     "executor.tls.keyfile: unknown key"),
])
def test_bad_tls_sections_name_the_key(tls, address, message, tmp_path):
    config = write_yaml(tmp_path / "c.yaml", {**SMALL, "executor": {"kind": "dask", "address": address, "tls": tls}})
    result = invoke("optimize", "--config", config, "--run-dir", tmp_path / "run")
    err = stderr_of(result)
    assert result.exit_code == 2 and message in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in result.output


@needs_dask
@pytest.mark.parametrize("missing", ["ca_file", "cert", "key"])
def test_a_missing_tls_file_is_one_line_exit_2_before_any_work(missing, tmp_path):
    """Files beside the config; the one missing is named with its path, nothing is written."""
    files = {"ca_file": "ca.pem", "cert": "me.pem", "key": "me.key"}
    for key, name in files.items():
        if key != missing:
            (tmp_path / name).write_text("-----BEGIN CERTIFICATE-----\n")
    executor = {"kind": "dask", "address": "tls://127.0.0.1:9", "tls": files}
    config = write_yaml(tmp_path / "c.yaml", {**SMALL, "executor": executor})
    result = invoke("optimize", "--config", config, "--run-dir", tmp_path / "run")
    err = stderr_of(result)
    assert result.exit_code == 2, result.output
    assert err.strip().splitlines() == [
        f"soc optimize: error: executor.tls.{missing}: no such file {str(tmp_path / files[missing])!r} "
        "(a PEM file; relative paths are beside the config file)"], err
    assert not (tmp_path / "run" / "nominal.h5").exists()


@pytest.mark.parametrize("address, plain", [
    ("tcp://10.1.2.3:8786", True),
    ("10.1.2.3:8786", True),                   # no scheme: Dask's default, tcp
    ("ws://192.168.1.1:8786", True),
    ("tcp://[2001:db8::1]:8786", True),
    ("tcp://127.0.0.1:8786", False),
    ("tcp://127.0.1.1:8786", False),
    ("tcp://[::1]:8786", False),
    ("tcp://localhost:8786", False),
    ("tls://10.1.2.3:8786", False),            # encrypted and authenticated
    ("wss://10.1.2.3:8786", False),
])
def test_which_addresses_are_plain_to_another_host(address, plain):
    assert plain_to_another_host(address) is plain


@needs_dask
def test_plain_tcp_to_another_host_warns_in_one_line(monkeypatch, capsys):
    """The warning comes before the connection (here refused at once by a stand-in client)."""
    def refuse(*args, **kwargs):
        raise OSError("connection refused")

    monkeypatch.setattr(distributed, "Client", refuse)
    model = build_model({"name": "heat1d", "params": {"n": 10}})
    ex = DaskExecutor(model, address="tcp://10.1.2.3:8786")
    with pytest.raises(ConfigError, match="cannot reach a Dask scheduler at 'tcp://10.1.2.3:8786'"):
        ex._connect()
    err = capsys.readouterr().err
    assert err.splitlines() == [
        "soc: warning: executor.address 'tcp://10.1.2.3:8786' is plain TCP to another host: unauthenticated and "
        "unencrypted (whoever reaches it can run code in its workers, and read the tasks); a tls:// address with "
        "executor.tls secures it"], err
    with pytest.raises(ConfigError):
        DaskExecutor(model, address="tcp://127.0.0.1:8786")._connect()      # loopback: no warning
    assert capsys.readouterr().err == ""


@needs_dask
def test_the_tls_files_reach_the_client(tmp_path, monkeypatch):
    """executor.tls becomes the client's Security: these CA, certificate and key, encryption required."""
    for name in ("ca.pem", "me.pem", "me.key"):
        (tmp_path / name).write_text("pem")
    seen = {}

    def client(address, timeout=None, security=None):
        seen.update(address=address, security=security)
        raise OSError("stand-in")

    monkeypatch.setattr(distributed, "Client", client)
    cfg = config_from_dict({"executor": {"kind": "dask", "address": "tls://10.1.2.3:8786",
                                         "tls": {"ca_file": "ca.pem", "cert": "me.pem", "key": "me.key"}}})
    model = build_model({"name": "heat1d", "params": {"n": 10}}, base_dir=tmp_path)
    with pytest.raises(ConfigError):
        open_executor(cfg.executor, model)._connect()
    security = seen["security"]
    assert (security.tls_ca_file, security.tls_client_cert, security.tls_client_key) == (
        str(tmp_path / "ca.pem"), str(tmp_path / "me.pem"), str(tmp_path / "me.key"))
    assert security.require_encryption


@needs_dask
def test_the_tls_cluster_gives_the_in_process_bits(tmp_path):
    """The smoke pipeline in this process, then its evaluate again on soc's own (TLS)
    LocalCluster, runs in chunks of 50: evaluation.h5's datasets identical, bit for bit."""
    import h5py
    import numpy as np

    from soc_cli import load_config
    from soc_cli.stages import run_pipeline
    from soc_cli.stages.pipeline import stage_module

    config = write_yaml(tmp_path / "smoke.yaml", {**SMALL, "evaluate": {**SMALL["evaluate"], "figures": False}})
    run_pipeline(load_config(config), tmp_path / "run")
    local = tmp_path / "local.h5"
    os.replace(tmp_path / "run" / "evaluation.h5", local)
    cfg = load_config(config).with_overrides({"executor.kind": "dask", "executor.workers": 2, "executor.chunk": 50})
    stage_module("evaluate").run(cfg, tmp_path / "run")

    def datasets(path):
        out = {}
        with h5py.File(path, "r") as fh:
            fh.visititems(lambda name, item: out.__setitem__(name, item[()])
                          if isinstance(item, h5py.Dataset) else None)
        return out

    a, b = datasets(local), datasets(tmp_path / "run" / "evaluation.h5")
    assert a and set(a) == set(b)
    for name in a:
        assert a[name].dtype == b[name].dtype and np.array_equal(a[name], b[name]), name
