"""Who may reach the server (Host, Origin, token) and what ``serve`` refuses before it starts.

Real server, real HTTP and websocket clients: a page on another site must not open a websocket
to the tool, a DNS-rebound name must not fetch its pages, and a server bound beyond loopback
answers only requests that carry its token.
"""

from __future__ import annotations

import http.client
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from annotator.app._guard import AccessGuard

REPO = Path(__file__).resolve().parents[1]


class _NoSegmenter:
    """The guard is tested without SAM: these tests never click."""


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from annotator.demo import DemoConfig, generate_demo

    root = tmp_path_factory.mktemp("demo")
    generate_demo(root / "data", DemoConfig(frames=1, seed=0))
    return root


def _serve(demo, tmp_path, host):
    from annotator.app import AnnotationApp

    app = AnnotationApp(demo / "data", labels_dir=tmp_path / "labels", segmenter=_NoSegmenter())
    port = app.start(host=host, port=0)
    return app, port


def _get(port, path="/", **headers):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", path, headers=headers)
    response = conn.getresponse()
    body = response.read()
    conn.close()
    return response.status, response.getheader("Set-Cookie"), body


def _websocket(port, *, origin=None, host=None, cookie=None, path="/"):
    """True when the handshake is accepted, False on a 403."""
    headers = {"Cookie": cookie} if cookie else {}
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)  # Host: the URI's, the socket: ours
    try:
        with connect(f"ws://{host or f'127.0.0.1:{port}'}{path}", sock=sock, origin=origin,
                     additional_headers=headers, subprotocols=["viser-v0"], open_timeout=10):
            return True
    except InvalidStatus as exc:
        assert exc.response.status_code == 403
        return False


@pytest.fixture
def loopback(demo, tmp_path):
    app, port = _serve(demo, tmp_path, "127.0.0.1")
    yield app, port
    app.stop()


def test_loopback_server_refuses_foreign_origin_and_host(loopback):
    app, port = loopback
    assert app.guard.token is None and app.url == f"http://localhost:{port}"
    assert _get(port, Host=f"127.0.0.1:{port}")[0] == 200
    assert _get(port, Host=f"localhost:{port}")[0] == 200
    status, _, body = _get(port, Host=f"evil.example.com:{port}")  # DNS rebinding
    assert status == 403 and b"evil.example.com" in body
    assert _get(port)[0] == 200  # http.client sends Host 127.0.0.1:port itself
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.putrequest("GET", "/", skip_host=True)
    conn.putheader("Host", f"127.0.0.1:{port}")
    conn.putheader("Host", f"evil.example.com:{port}")
    conn.endheaders()
    assert conn.getresponse().status == 403  # two Host headers: refused, not a server error
    conn.close()

    assert _websocket(port, origin=f"http://127.0.0.1:{port}")
    assert _websocket(port, origin=f"http://localhost:{port}", host=f"localhost:{port}")
    assert _websocket(port)  # no Origin: not a browser page, nothing a web site can make
    assert not _websocket(port, origin="http://evil.example.com")
    assert not _websocket(port, origin=f"http://127.0.0.1:{port + 1}")  # another local page
    assert not _websocket(port, origin="null")
    assert not _websocket(port, origin="http://evil.example.com", host="evil.example.com")


def test_server_beyond_loopback_needs_its_token(demo, tmp_path):
    app, port = _serve(demo, tmp_path, "0.0.0.0")
    try:
        token = app.guard.token
        assert token and app.url.endswith(f":{port}/?token={token}")
        assert _get(port)[0] == 403
        assert _get(port, "/?token=wrong")[0] == 403
        status, cookie, _ = _get(port, f"/?token={token}")
        assert status == 200 and cookie.startswith(f"annotator-token-{port}={token};") and "HttpOnly" in cookie
        cookie_pair = cookie.split(";", 1)[0]
        assert _get(port, "/index.html", Cookie=cookie_pair)[0] == 200  # the page's scripts: cookie only
        assert _get(port, Cookie=f"annotator-token-{port}=wrong")[0] == 403
        assert _get(port, f"/?token={token}", Host=f"evil.example.com:{port}")[0] == 403

        assert not _websocket(port, origin=f"http://127.0.0.1:{port}")
        assert _websocket(port, origin=f"http://127.0.0.1:{port}", cookie=cookie_pair)
        assert _websocket(port, path=f"/?token={token}")
        assert not _websocket(port, origin="http://evil.example.com", cookie=cookie_pair)
    finally:
        app.stop()


def test_guard_rules_without_a_server():
    guard = AccessGuard.for_bind("127.0.0.1", allow_hosts=["annotate.lab.example"])
    ok = {"Host": "annotate.lab.example"}

    class Headers(dict):
        def get_all(self, key):
            return [self[key]] if key in self else []

    assert guard.refusal(Headers(ok), "/", 8080) is None
    assert guard.refusal(Headers({"Host": "[::1]:8080"}), "/", 8080) is None
    assert "one Host" in guard.refusal(Headers(), "/", 8080)
    assert "Origin" in guard.refusal(Headers(ok, Origin="https://annotate.lab.example:444"), "/", 8080)
    assert "Origin" in guard.refusal(Headers(ok, Origin="file://"), "/", 8080)
    assert guard.refusal(Headers(ok, Origin="https://annotate.lab.example"), "/", 8080) is None


@pytest.fixture
def busy_port():
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        yield held.getsockname()[1]


def _serve_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "annotator", "serve", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


@pytest.mark.parametrize("make_args", [
    lambda d, t, busy: [str(d), "--port", "99999"],
    lambda d, t, busy: [str(d), "--port", "-1"],
    lambda d, t, busy: [str(d), "--host", "nosuch.invalid"],
    lambda d, t, busy: [str(d), "--host", "10.254.254.254", "--port", "0"],
    lambda d, t, busy: [str(d), "--sensor", "nosuch"],
    lambda d, t, busy: [str(d), "--preset", "rqq"],
    lambda d, t, busy: [str(d), "--ontology", str(t / "not-an-ontology.json")],
    lambda d, t, busy: [str(d), "--labels-dir", str(t / "a-file")],
    lambda d, t, busy: [str(t / "corrupt")],
    lambda d, t, busy: [str(t / "missing")],
    lambda d, t, busy: [str(d), "--sam-threads", "0"],
    lambda d, t, busy: [str(d), "--point-size", "nan"],
    lambda d, t, busy: [str(d), "--port", str(busy)],
])
def test_serve_refuses_bad_start_in_one_line(demo, tmp_path, make_args, busy_port):
    (tmp_path / "not-an-ontology.json").write_text("{ nope")
    (tmp_path / "a-file").write_text("")
    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / "000000.bin").write_bytes(b"\x00" * 7)
    result = _serve_cli(*make_args(demo / "data", tmp_path, busy_port))  # a hang fails through the timeout
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("annotator: error: "), result.stderr
    assert "serving" not in result.stdout


def test_token_on_loopback_for_a_shared_machine(demo, tmp_path):
    from annotator.app import AnnotationApp

    app = AnnotationApp(demo / "data", labels_dir=tmp_path / "labels", segmenter=_NoSegmenter())
    port = app.start(host="127.0.0.1", port=0, token=True)
    try:
        token = app.guard.token
        assert token and app.url == f"http://localhost:{port}/?token={token}"
        assert _get(port)[0] == 403, "another local user without the URL is refused"
        status, cookie, _ = _get(port, f"/?token={token}")
        assert status == 200 and cookie
        assert not _websocket(port, origin=f"http://127.0.0.1:{port}")
        assert _websocket(port, path=f"/?token={token}")
    finally:
        app.stop()


def test_the_printed_url_reaches_the_server_on_another_loopback_address(demo, tmp_path):
    """``--host 127.0.0.2`` printed http://localhost:PORT, which reaches 127.0.0.1 only."""
    proc = subprocess.Popen([sys.executable, "-m", "annotator", "serve", str(demo / "data"), "--host", "127.0.0.2",
                             "--port", "0", "--labels-dir", str(tmp_path / "labels"), "--token"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        line = proc.stdout.readline()
        url = line.rsplit(" at ", 1)[1].strip()
        assert url.startswith("http://127.0.0.2:") and "?token=" in url, line
        from urllib.parse import urlsplit

        parts = urlsplit(url)
        conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=10)
        conn.request("GET", f"{parts.path}?{parts.query}")
        assert conn.getresponse().status == 200, "the printed URL, as printed, gets the page"
        conn.close()
    finally:
        proc.send_signal(2)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
