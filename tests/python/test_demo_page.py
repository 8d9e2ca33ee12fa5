"""The demo page in a real browser: Debian's Chromium, headless, driven by Playwright,
with a speech file played as the microphone. Start, frames arrive, the face moves, the
page logs no errors; a full server is shown to the person in words."""

import subprocess
import time
from pathlib import Path

import pytest
from playwright.sync_api import sync_playwright

CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def speech_wav(tmp_path_factory):
    d = tmp_path_factory.mktemp("mic")
    raw, out = d / "raw.wav", d / "mic.wav"
    text = "Hello there. My name is Bob, and I would like a bowl of warm soup, please. " * 3
    subprocess.run(["espeak-ng", "-w", str(raw), text], check=True)
    # Chromium's fake capture device takes 16-bit PCM WAV.
    subprocess.run(["sox", str(raw), "-r", "48000", "-c", "1", "-b", "16", str(out)], check=True)
    return out


def browser(p, wav):
    return p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=[
        "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
        f"--use-file-for-fake-audio-capture={wav}", "--autoplay-policy=no-user-gesture-required",
        "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-sandbox"])


def test_the_page_streams_the_microphone_and_the_face_moves(server, speech_wav):
    url = f"http://{server['http']}/"
    errors = []
    with sync_playwright() as p:
        b = browser(p, speech_wav)
        page = b.new_page(viewport={"width": 1100, "height": 700})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        page.wait_for_function("document.querySelectorAll('#model option').length > 0", timeout=30000)
        options = page.eval_on_selector_all("#model option", "os => os.map(o => o.value)")
        assert "default" in options and "lookahead" in options
        page.click("#start")
        page.wait_for_function("window.facestreamDemo.frames > 30", timeout=30000)
        shots, jaws = [], []
        for _ in range(6):
            shots.append(page.locator("#face").screenshot())
            jaws.append(page.evaluate("window.facestreamDemo.weights.jawOpen || 0"))
            time.sleep(0.4)
        # The page mid-sentence, for a person to look at (docs/demo-page.png is one).
        page.screenshot(path=str(Path(__file__).resolve().parents[2] / "target" / "demo-page.png"))
        frames = page.evaluate("window.facestreamDemo.frames")
        state = page.evaluate("window.facestreamDemo.state")
        status = page.inner_text("#status")
        e2e = page.inner_text("#e2e-latency")
        page.click("#stop")
        page.wait_for_function("['ended', 'idle'].includes(window.facestreamDemo.state)", timeout=30000)
        b.close()
    assert state == "streaming", status
    assert frames > 30
    assert len(set(shots)) > 1, "the face did not move between screenshots"
    assert max(jaws) > 0.1, f"the jaw never opened: {jaws}"
    assert e2e.endswith("ms"), e2e
    assert not errors, errors


def test_a_full_server_is_said_in_words_with_a_retry(tmp_path, speech_wav):
    """Also: a server with API keys, the page opened with ?access_token=KEY."""
    from conftest import spawn_server, stop_server
    keys = tmp_path / "keys.txt"
    keys.write_text("demo:page-key\n")
    proc, found = spawn_server(["--max-sessions", "1", "--api-keys-file", str(keys)])
    try:
        url = f"http://{found['http']}/?access_token=page-key"
        with sync_playwright() as p:
            b = browser(p, speech_wav)
            locked = b.new_page()
            locked.goto(f"http://{found['http']}/")
            locked.wait_for_function("window.facestreamDemo.state === 'error'", timeout=30000)
            assert "/v1/models answered 401" in locked.inner_text("#status")
            holder = b.new_page()
            holder.goto(url)
            holder.wait_for_function("document.querySelectorAll('#model option').length > 0", timeout=30000)
            holder.click("#start")
            holder.wait_for_function("window.facestreamDemo.state === 'streaming'", timeout=30000)
            page = b.new_page()
            page.goto(url)
            page.wait_for_function("document.querySelectorAll('#model option').length > 0", timeout=30000)
            page.click("#start")
            page.wait_for_function("window.facestreamDemo.state === 'error'", timeout=30000)
            message = page.inner_text("#status")
            assert "The server is full" in message
            assert page.is_visible("#retry")
            holder.click("#stop")
            holder.wait_for_function("['ended', 'idle'].includes(window.facestreamDemo.state)", timeout=30000)
            page.click("#retry")
            page.wait_for_function("window.facestreamDemo.state === 'streaming'", timeout=30000)
            b.close()
    finally:
        stop_server(proc)


def test_a_file_plays_and_a_refused_microphone_is_said_in_words(server, speech_wav):
    url = f"http://{server['http']}/"
    errors = []
    with sync_playwright() as p:
        # No fake UI: the permission prompt is refused, as a person clicking "Block" does.
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=[
            "--use-fake-device-for-media-stream", "--autoplay-policy=no-user-gesture-required",
            "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-sandbox"])
        context = b.new_context()
        context.clear_permissions()
        page = context.new_page()
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        page.wait_for_function("document.querySelectorAll('#model option').length > 0", timeout=30000)
        page.click("#start")
        page.wait_for_function("window.facestreamDemo.state === 'error'", timeout=30000)
        assert "Microphone access was refused" in page.inner_text("#status")
        assert page.is_visible("#retry")
        # Without a microphone, a file: it plays and animates the face.
        page.select_option("#model", "lookahead")
        page.set_input_files("#file", str(speech_wav))
        page.wait_for_function("window.facestreamDemo.frames > 20", timeout=30000)
        assert "Playing mic.wav" in page.inner_text("#status")
        assert page.inner_text("#look-ahead") == "98.7 ms"
        b.close()
    assert not errors, errors
