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


# Allison prompts (held out of training) with closures, open and rounded vowels in them.
FACE_PROMPTS = ["vm-mailboxfull", "vm-msgforwarded", "vm-nobodyavail", "vm-newpassword", "vm-forward",
                "vm-goodbye", "vm-mismatch"]


def mouth_measures(png: bytes) -> dict:
    """What a person sees of the mouth in a screenshot of its region: the open area (the
    dark cavity, teeth and tongue between the lips, in pixels) and the lips' width (the
    widest row of lip-coloured pixels)."""
    import io

    import numpy as np
    from PIL import Image
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    cavity = (r + g + b) < 180
    teeth = (r > 200) & (g > 200) & (b > 190)
    lips = (r - g > 70) & (r - b > 45) & (r > 120)
    rows = lips.sum(axis=1)
    return {"open": int((cavity | teeth).sum()), "lip_width": int(rows.max()) if rows.size else 0}


def test_the_face_closes_opens_and_rounds_its_mouth_with_the_speech(server, tmp_path):
    """Real recorded speech (Allison's prompts, phone times by pocketsphinx) played as a
    file; then the page shows again the frames at the middles of the longest closures
    (p/b/m), open vowels and rounded vowels (`facestreamDemo.show`), and the mouth in
    each screenshot must read as what was said: more open on the open vowels than on the
    closures, narrower lips on the rounded vowels than on the open ones. The screenshots
    are kept (target/demo-face-*.png; docs/demo-page.png is demo-face-open-bars.png)."""
    import numpy as np

    from facestream_train import articulation, realspeech
    from test_arkit_map import real_speech
    wav = real_speech(tmp_path, 48000, FACE_PROMPTS)
    by_name = {p.name: p for p in realspeech.allison_prompts()}
    # A prompt the aligner cannot follow keeps its place in the file, with no phones.
    phones, offset, aligned = [], 0.0, 0
    for name in FACE_PROMPTS:
        prompt = by_name[name]
        doc = realspeech.align(prompt, tmp_path / "align")
        if "phones" in doc:
            phones += [(ph, offset + s, offset + e) for ph, s, e in doc["phones"]]
            aligned += 1
        x, rate = realspeech.read_audio(prompt.path)
        offset += len(x) / rate
    assert aligned >= 5, f"only {aligned} of {len(FACE_PROMPTS)} prompts aligned"
    out_dir = Path(__file__).resolve().parents[2] / "target"
    errors = []
    with sync_playwright() as p:
        b = browser(p, wav)
        page = b.new_page(viewport={"width": 1100, "height": 1000})
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"http://{server['http']}/")
        page.wait_for_function("document.querySelectorAll('#model option').length > 0", timeout=30000)
        page.set_input_files("#file", str(wav))
        page.wait_for_function("window.facestreamDemo.state === 'ended'", timeout=120000)
        kept = page.evaluate("window.facestreamDemo.keptFrames()")
        frames = max(kept) + 1
        assert frames >= int(offset * 30) - 1, f"{frames} frames for {offset:.1f} s"
        class_of = {v: label for label, visemes in articulation.CLASSES.items() for v in visemes}
        classes = [class_of.get(v, "other") for v in articulation.frame_classes(phones, frames)]

        def middles(label: str, count: int = 5) -> list[int]:
            runs, k = [], 0
            while k < frames:
                j = k
                while j < frames and classes[j] == label:
                    j += 1
                if j > k:
                    runs.append((j - k, (k + j - 1) // 2))
                k = max(j, k + 1)
            return [m for _, m in sorted(runs, reverse=True)[:count]]

        seen = {}
        for label in ("bilabial", "open", "rounded"):
            picks = middles(label)
            assert len(picks) >= 3, f"only {len(picks)} {label} stretches in the prompts"
            seen[label] = []
            for k, index in enumerate(picks):
                assert page.evaluate("i => window.facestreamDemo.show(i)", index), f"frame {index} not kept"
                box = page.evaluate("window.facestreamDemo.mouthBox()")
                shot = page.screenshot(clip=box)
                (out_dir / f"demo-face-{label}-{k}.png").write_bytes(shot)
                if k == 0:
                    page.screenshot(path=str(out_dir / f"demo-face-{label}.png"))
                seen[label].append(mouth_measures(shot))
        # The bars: one per ARKit channel, following the frame shown.
        page.check("#show-bars")
        page.evaluate("i => window.facestreamDemo.show(i)", middles("open")[0])
        page.screenshot(path=str(out_dir / "demo-face-open-bars.png"))
        bars = page.eval_on_selector_all("#bars .bar", "bs => bs.map(b => [b.dataset.channel, "
                                         "parseFloat(b.querySelector('.fill').style.width)])")
        shown = page.evaluate("i => window.facestreamDemo.frameWeights(i)", middles("open")[0])
        b.close()
    assert not errors, errors
    median = {label: {key: float(np.median([m[key] for m in ms])) for key in ("open", "lip_width")}
              for label, ms in seen.items()}
    assert median["open"]["open"] > 1.5 * median["bilabial"]["open"] + 20, median
    assert median["rounded"]["lip_width"] < 0.92 * median["open"]["lip_width"], median
    assert len(bars) == 52 and bars[0][0] == "eyeBlinkLeft", bars[:3]
    for name, width in bars:
        assert abs(width - 100 * min(1.0, max(0.0, shown[name]))) < 0.06, (name, width, shown[name])
