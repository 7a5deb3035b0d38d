"""model.TextEncoder against a stalled, healthy or switched-off Hugging Face hub, never the internet
(issue #14), and model.py's command-line errors.

A local HTTP server on 127.0.0.1 (a free port, daemon threads, shut down by the fixture) plays the hub:
$HF_ENDPOINT points at it, huggingface_hub's cache is a temporary folder and its offline flag is off, and
every name lookup other than the loopback address is refused and recorded (the tests assert none).
  * stalled hub: answers the model-info probe at once, then either sends a file's headers and 1000 of
    its bytes and nothing more ('body'), or never answers the file's metadata request ('metadata'):
    'clip' raises EncoderUnavailable naming the stalled URL and 'auto' falls back to MiniLM, both within
    the deadline model.TextEncoder states (timeout + stall seconds) and not before `stall` seconds.
  * healthy hub: serves a tiny CLIP (the real classes, random weights); 'clip' downloads it, encodes as
    the model loaded straight from its folder does, and loads it again from the cache with the server
    gone and every socket refused.
  * no hub listening: 'clip' fails at once, naming the refused URL.
  * offline mode (HF_HUB_OFFLINE=1, TRANSFORMERS_OFFLINE=1, or huggingface_hub's flag fixed at import):
    the message names the setting and says the hub was not contacted; no request is made.
Also `python model.py` with an unknown preset or a bad override: one `model.py: error:` line naming the
value (the traceback only with --debug).

Run: OMP_NUM_THREADS=1 python -m pytest -q tests/test_text_encoder_hub.py
"""
from __future__ import annotations

import hashlib
import http.server
import logging
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

import model as M
from conftest import tiny_clip

REPO = "hiveformer-tests/clip-on-a-local-hub"  # in no cache: every test starts from an empty one
COMMIT = "0123456789abcdef0123456789abcdef01234567"
TIMEOUT, STALL = 2.0, 1.0  # the deadline under test: probe answer, then longest wait without progress
SLACK = 2.0  # thread start-up and polling on a loaded 2-core machine
LOOPBACK = ("127.0.0.1", "localhost", "::1")
ROOT = Path(__file__).resolve().parents[1]


class LocalHub:
    """A Hugging Face hub stand-in on 127.0.0.1. files: name -> content served for REPO, or None: a stalled
    hub that claims every file, then stalls its download (`stall` 'body' or 'metadata')."""

    def __init__(self, files: dict[str, bytes] | None = None, stall: str = "body"):
        self.files, self.stall = files, stall
        self.requests: list[tuple[str, str]] = []
        self.release = threading.Event()  # ends the stalled answers (teardown)
        hub = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def _file(self) -> tuple[str | None, bytes | None]:  # (name, content) of a resolve URL
                prefix = f"/{REPO}/resolve/main/"
                if not self.path.startswith(prefix):
                    return None, None
                name = self.path[len(prefix):]
                if hub.files is None:
                    return name, b"\0" * 1_000_000
                return name, hub.files.get(name)

            def _headers(self, name: str | None, body: bytes | None):
                if body is None:  # the hub's way of saying "no such file" (or repo)
                    self.send_response(404)
                    self.send_header("X-Error-Code", "EntryNotFound" if name else "RepoNotFound")
                    self.send_header("X-Repo-Commit", COMMIT)
                    self.send_header("Content-Length", "0")
                else:
                    self.send_response(200)
                    self.send_header("X-Repo-Commit", COMMIT)
                    self.send_header("ETag", f'"{hashlib.sha256(body).hexdigest()}"')
                    self.send_header("Content-Length", str(len(body)))
                self.end_headers()

            def do_HEAD(self):
                hub.requests.append(("HEAD", self.path))
                if self.path == f"/api/models/{REPO}":  # the model-info probe: always answered at once
                    self.send_response(200)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                name, body = self._file()
                if hub.files is None and name and hub.stall == "metadata":
                    hub.release.wait(60)  # never answers the file's metadata request
                    return
                self._headers(name, body)

            def do_GET(self):
                hub.requests.append(("GET", self.path))
                name, body = self._file()
                self._headers(name, body)
                if body is None:
                    return
                if hub.files is None:  # the download starts, then stalls
                    self.wfile.write(body[:1000])
                    self.wfile.flush()
                    hub.release.wait(60)
                    return
                self.wfile.write(body)

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)  # port 0: a free port
        self.url = f"http://127.0.0.1:{self.server.server_port}"
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True, name="local-hub")
        self.thread.start()

    def close(self):
        self.release.set()
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(5)


class Guard:
    """Name lookups seen by the `network` fixture: .beyond = names other than the loopback address (all
    refused), .refused = (host, port) refused on the loopback after `.everything()`."""

    def __init__(self):
        self.beyond: list[str] = []
        self.refused: list[tuple[str, object]] = []
        self.loopback_ok = True

    def everything(self):
        """Refuse the loopback address too: no socket at all from now on."""
        self.loopback_ok = False


@pytest.fixture
def network(monkeypatch, tmp_path):
    """Only the loopback address resolves (every other name is refused and recorded, and must not occur);
    huggingface_hub: online, its cache under tmp_path; REPO plays CLIP."""
    import huggingface_hub.constants as hf
    guard, real = Guard(), socket.getaddrinfo

    def getaddrinfo(host, port, *args, **kwargs):
        name = host.decode() if isinstance(host, bytes) else str(host)
        if name not in LOOPBACK:
            guard.beyond.append(name)
            raise OSError(f"test: network access to {name!r} refused")
        if not guard.loopback_ok:  # (abandoned downloads of earlier tests may still retry their own ports)
            guard.refused.append((name, port))
            raise OSError(f"test: network access to {name}:{port} refused")
        return real(host, port, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    for var in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("NO_PROXY", ",".join(LOOPBACK))
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")  # tests/conftest.py sets both to 1
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "0")
    monkeypatch.setattr(hf, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(hf, "HF_HUB_CACHE", str(tmp_path / "hf-cache"))
    monkeypatch.setattr(M, "CLIP_NAME", REPO)
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")  # until a test starts its hub: nothing listens
    yield guard
    assert guard.beyond == [], f"requests beyond the loopback address: {guard.beyond}"


@pytest.fixture
def local_hub(monkeypatch):
    """Starts a LocalHub (arguments as LocalHub's), points $HF_ENDPOINT at it, always shuts it down."""
    hubs: list[LocalHub] = []

    import huggingface_hub.constants as hf

    def start(*args, **kwargs) -> LocalHub:
        hub = LocalHub(*args, **kwargs)
        hubs.append(hub)
        monkeypatch.setenv("HF_ENDPOINT", hub.url)
        # as if $HF_ENDPOINT had been set before huggingface_hub was imported: it also sends requests of its
        # own to constants.ENDPOINT (e.g. GET /api/agent-harnesses once per process, huggingface_hub 2.x)
        monkeypatch.setattr(hf, "HUGGINGFACE_CO_URL_TEMPLATE",
                            hf.HUGGINGFACE_CO_URL_TEMPLATE.replace(hf.ENDPOINT, hub.url))
        monkeypatch.setattr(hf, "ENDPOINT", hub.url)
        return hub

    try:
        yield start
    finally:
        for hub in hubs:
            hub.close()


def _ports(guard: Guard) -> set:
    return {int(port) for _, port in guard.refused if str(port).isdigit()}


def _file_requests(hub: LocalHub) -> set[tuple[str, str]]:
    """The requests for CLIP (probe and files), without huggingface_hub's own (the agent registry)."""
    return {r for r in hub.requests if f"/{REPO}" in r[1]}


@pytest.fixture(scope="module", autouse=True)
def clip_imported():
    """Import transformers' CLIP first (seconds on a busy CPU): the deadlines under test are the hub's."""
    import transformers
    return transformers.CLIPTextModel, transformers.CLIPTokenizer


# ----------------------------------------------------------------------------- stalled hub
@pytest.mark.parametrize("stall", ["body", "metadata"])
def test_clip_fails_within_the_deadline_naming_the_stalled_download(network, local_hub, stall):
    hub = local_hub(None, stall=stall)
    t0 = time.monotonic()
    with pytest.raises(M.EncoderUnavailable) as err:
        M.TextEncoder("clip", timeout=TIMEOUT, stall=STALL)
    elapsed = time.monotonic() - t0
    assert STALL <= elapsed <= TIMEOUT + STALL + SLACK, elapsed  # waited for the stall, and no longer
    url = f"{hub.url}/{REPO}/resolve/main/config.json"
    message = str(err.value)
    assert f"the download of {url} stalled" in message and f"for {STALL:g} s" in message, message
    assert err.value.cause in message and "--text-encoder minilm" in message
    expected = {("HEAD", f"/api/models/{REPO}"), ("HEAD", f"/{REPO}/resolve/main/config.json")}
    if stall == "body":
        expected.add(("GET", f"/{REPO}/resolve/main/config.json"))
    assert _file_requests(hub) == expected, hub.requests  # it was the download that stalled, not the probe


def test_auto_falls_back_to_minilm_within_the_deadline_when_downloads_stall(network, local_hub, caplog):
    hub = local_hub(None, stall="body")
    t0 = time.time()
    with caplog.at_level(logging.WARNING, logger="hiveformer.model"):
        enc = M.TextEncoder("auto", timeout=TIMEOUT, stall=STALL)
    warnings = [r for r in caplog.records if r.name == "hiveformer.model" and "using MiniLM" in r.getMessage()]
    assert len(warnings) == 1 and enc.name == "minilm" and enc.dim == 384
    decided = warnings[0].created - t0  # when it gave up on CLIP (loading MiniLM comes after)
    assert STALL <= decided <= TIMEOUT + STALL + SLACK, decided
    url = f"{hub.url}/{REPO}/resolve/main/config.json"
    assert f"the download of {url} stalled" in warnings[0].getMessage(), warnings[0].getMessage()
    assert ("GET", f"/{REPO}/resolve/main/config.json") in hub.requests
    feats, mask = enc.encode(["push the red button"])
    assert feats.shape[-1] == 384 and mask.any()


def test_clip_fails_at_once_naming_the_url_when_nothing_listens(network, monkeypatch):
    with socket.socket() as s:  # a free loopback port, closed again: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("HF_ENDPOINT", f"http://127.0.0.1:{port}")
    t0 = time.monotonic()
    with pytest.raises(M.EncoderUnavailable) as err:
        M.TextEncoder("clip", timeout=TIMEOUT, stall=STALL)
    assert time.monotonic() - t0 < TIMEOUT  # refused at once: no need to wait for the probe's timeout
    assert f"no network path to http://127.0.0.1:{port}/api/models/{REPO}" in err.value.cause, str(err.value)
    assert "refused" in err.value.cause.lower()


# ----------------------------------------------------------------------------- healthy hub, then the cache
def _tiny_clip(folder: Path):
    """A randomly initialised CLIP text model of the real class and a BPE tokenizer, saved to `folder`."""
    tiny_clip(folder, layers=1)


def test_clip_downloads_from_a_healthy_hub_then_loads_from_the_cache_without_network(network, local_hub, tmp_path):
    from transformers import CLIPTextModel, CLIPTokenizer
    src = tmp_path / "tiny-clip"
    _tiny_clip(src)
    files = {p.name: p.read_bytes() for p in src.iterdir() if p.is_file()}
    hub = local_hub(files)
    enc = M.TextEncoder("clip", timeout=TIMEOUT, stall=5.0)
    assert (enc.name, enc.source, enc.dim) == ("clip", REPO, 32)
    got = {path.rsplit("/", 1)[1] for method, path in hub.requests if method == "GET"}
    assert "config.json" in got and "model.safetensors" in got and "pytorch_model.bin" not in got, got
    texts = ["push the red button", "push it, then stop!"]
    feats, mask = enc.encode(texts)
    tok, ref = CLIPTokenizer.from_pretrained(src), CLIPTextModel.from_pretrained(src).eval()
    for i, text in enumerate(texts):  # the same features as the model loaded straight from its folder
        ids = tok([text], return_tensors="pt")
        with torch.no_grad():
            h = ref(**ids).last_hidden_state[0]
        n = ids["input_ids"].shape[1]
        assert int(mask[i].sum()) == n and torch.allclose(feats[i, :n], h, atol=1e-5)

    hub.close()
    network.everything()  # no socket at all from here on
    n_requests = len(hub.requests)
    again = M.TextEncoder("clip", timeout=TIMEOUT, stall=STALL)
    assert again.name == "clip" and torch.equal(again.encode(texts)[0], feats)
    assert len(hub.requests) == n_requests and hub.server.server_port not in _ports(network)  # the cache alone


# ----------------------------------------------------------------------------- offline mode
@pytest.mark.parametrize("setting, name", [("HF_HUB_OFFLINE", "clip"), ("TRANSFORMERS_OFFLINE", "auto"),
                                           ("library", "clip")])
def test_offline_mode_is_named_and_nothing_is_probed(network, local_hub, monkeypatch, caplog, setting, name):
    import huggingface_hub.constants as hf
    hub = local_hub(None)  # would stall: it must not even be asked
    network.everything()
    monkeypatch.delenv("HF_HUB_OFFLINE")
    monkeypatch.delenv("TRANSFORMERS_OFFLINE")
    monkeypatch.setattr(hf, "HF_HUB_OFFLINE", True)  # as huggingface_hub reads either variable at import
    if setting == "library":  # set when huggingface_hub was imported, unset since
        expected = "offline mode is set (huggingface_hub.constants.HF_HUB_OFFLINE"
    else:
        monkeypatch.setenv(setting, "1")
        expected = f"offline mode is set ({setting}=1), so the hub was not contacted"
    if name == "clip":
        with pytest.raises(M.EncoderUnavailable) as err:
            M.TextEncoder("clip", timeout=TIMEOUT, stall=STALL)
        message = str(err.value)
    else:
        with caplog.at_level(logging.WARNING, logger="hiveformer.model"):
            enc = M.TextEncoder("auto", timeout=TIMEOUT, stall=STALL)
        assert enc.name == "minilm"
        message = " ".join(r.getMessage() for r in caplog.records if r.name == "hiveformer.model")
    assert expected in message and "unreachable" not in message and "within" not in message, message
    assert hub.requests == [] and hub.server.server_port not in _ports(network)  # nothing probed or requested


# ----------------------------------------------------------------------------- command line
@pytest.mark.parametrize("argv, names", [
    (["--preset", "R9"], "'R9'"),
    (["--tokens", "pixel"], "'pixel'"),
    (["--image-size", "100"], "image_size=100"),
    (["--heads", "0"], "heads=0"),
    (["--bench", "--batch-size", "0"], "--batch-size 0"),
])
def test_cli_user_errors_end_in_one_error_line_naming_the_value(monkeypatch, argv, names):
    monkeypatch.setattr(sys, "argv", ["model.py", *argv])
    with pytest.raises(SystemExit) as err:
        M.main()
    message = str(err.value)  # sim.fail: the SystemExit's text is the line printed, its code 2
    assert err.value.code == 2 and message.startswith("model.py: error: ") and "\n" not in message
    assert names in message, message
    monkeypatch.setattr(sys, "argv", ["model.py", *argv, "--debug"])
    with pytest.raises(Exception) as raw:  # --debug: the original exception, with its traceback
        M.main()
    assert not isinstance(raw.value, SystemExit)


@pytest.mark.parametrize("argv, names", [(["--image-size", "abc"],
                                          "--image-size: invalid literal for int() with base 10: 'abc'"),
                                         (["--no-such-flag"], "--no-such-flag")])
def test_cli_malformed_arguments_print_one_error_line_without_the_usage(monkeypatch, capsys, argv, names):
    monkeypatch.setattr(sys, "argv", ["model.py", *argv])
    with pytest.raises(SystemExit) as err:
        M.main()
    lines = capsys.readouterr().err.strip().splitlines()
    assert err.value.code == 2 and len(lines) == 1 and lines[0].startswith("model.py: error: "), lines
    assert names in lines[0] and "--help" in lines[0]


def test_cli_unknown_preset_prints_one_line_and_no_traceback():
    r = subprocess.run([sys.executable, "model.py", "--preset", "R9", "--summary"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and "Traceback" not in r.stderr
    assert r.stderr.startswith("model.py: error: unknown preset 'R9'; known: hiveformer"), r.stderr
