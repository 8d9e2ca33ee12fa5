"""FacestreamAnimator in Pipecat pipelines run by Pipecat's own test utilities
(pipecat.tests.utils.run_test), against real servers."""

import asyncio
import base64
import os
import signal

from pipecat.frames.frames import InterruptionFrame, TTSAudioRawFrame, TTSStartedFrame, TTSStoppedFrame
from pipecat.processors.frameworks.rtvi.frames import RTVIServerMessageFrame
from pipecat.tests.utils import SleepFrame, run_test

from conftest import spawn, stop
from facestream.pipecat import FaceAnimationFrame, FacestreamAnimator

CHUNK = 640  # 20 ms at 16 kHz, s16 mono


def tts(pcm):
    return [TTSAudioRawFrame(audio=pcm[i:i + CHUNK], sample_rate=16000, num_channels=1)
            for i in range(0, len(pcm), CHUNK)]


def owed(pcm):
    return -(-(len(pcm) // 2) * 30 // 16000)


def faces(down):
    return [f for f in down if isinstance(f, FaceAnimationFrame)]


def test_an_utterance_gives_one_face_frame_per_video_frame_in_order(server, speech):
    animator = FacestreamAnimator(f"grpc://{server['grpc']}", rtvi=True)
    audio = tts(speech)
    down, _ = asyncio.run(run_test(animator, frames_to_send=[TTSStartedFrame(), *audio, TTSStoppedFrame()]))
    got = faces(down)
    assert [f.index for f in got] == list(range(owed(speech)))
    assert sum(isinstance(f, TTSAudioRawFrame) for f in down) == len(audio), "the audio goes on unchanged"
    assert len(got[0].weights) == 52 and max(f.weights["jawOpen"] for f in got) > 0.1
    assert all(abs(f.timestamp - f.index / 30) < 1e-9 for f in got)
    messages = [f for f in down if isinstance(f, RTVIServerMessageFrame)]
    assert [m.data["index"] for m in messages] == [f.index for f in got]
    assert messages[0].data["type"] == "facestream-frame" and "jawOpen" in messages[0].data["weights"]
    assert animator.sessions == 1


def test_an_interruption_ends_the_session_and_the_next_utterance_starts_anew(server, speech):
    animator = FacestreamAnimator(f"grpc://{server['grpc']}", rig="facewarehouse_46")
    audio = tts(speech)
    half = len(audio) // 2
    frames = [TTSStartedFrame(), *audio[:half], SleepFrame(0.3), InterruptionFrame(),
              TTSStartedFrame(), *audio, TTSStoppedFrame()]
    down, _ = asyncio.run(run_test(animator, frames_to_send=frames))
    got = faces(down)
    assert animator.sessions == 2
    sessions = []
    for f in got:
        if not sessions or sessions[-1][0] != f.session_id:
            sessions.append((f.session_id, []))
        sessions[-1][1].append(f.index)
    assert len(sessions) == 2, [s[0] for s in sessions]
    first, second = sessions[0][1], sessions[1][1]
    assert first == list(range(len(first))) and 0 < len(first) < owed(speech)
    assert second == list(range(owed(speech))), "the next utterance is whole"
    cut = next(i for i, f in enumerate(down) if isinstance(f, InterruptionFrame))
    assert all(f.session_id == sessions[1][0] for f in faces(down[cut:])), "nothing of the first after the interruption"


def test_no_frame_is_lost_when_the_server_is_drained_mid_stream(speech):
    key = base64.b16encode(os.urandom(16)).decode()
    flags = ["--resume-key", key, "--shutdown-timeout-secs", "0.5"]
    a_proc, a = spawn(flags)
    b_proc, b = spawn(flags)
    try:
        animator = FacestreamAnimator(f"grpc://{a['grpc']}", others=[f"grpc://{b['grpc']}"])
        audio = tts(speech)
        half = len(audio) // 2

        async def drain_when_under_way():
            for _ in range(500):
                if animator.frames_pushed >= 10:
                    a_proc.send_signal(signal.SIGTERM)
                    return
                await asyncio.sleep(0.02)
            raise AssertionError("no frames to drain under")

        async def run():
            killer = asyncio.ensure_future(drain_when_under_way())
            down, _ = await run_test(animator, frames_to_send=[TTSStartedFrame(), *audio[:half], SleepFrame(2.0),
                                                               *audio[half:], TTSStoppedFrame()])
            await killer
            return down
        down = asyncio.run(run())
        assert a_proc.wait(timeout=30) == 0, "the first server drained and exited"
        assert [f.index for f in faces(down)] == list(range(owed(speech)))
        assert len({f.session_id for f in faces(down)}) == 1, "one session, resumed"
        assert animator.reconnects == 1, "it went on on the second server"
    finally:
        stop(a_proc)
        stop(b_proc)


def test_the_example_pipeline_runs(server, speech, tmp_path):
    import subprocess
    import sys
    import wave
    from pathlib import Path
    wav = tmp_path / "speech16k.wav"
    with wave.open(str(wav), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(16000)
        w.writeframes(speech)
    example = Path(__file__).resolve().parents[1] / "examples" / "pipecat_wav.py"
    r = subprocess.run([sys.executable, str(example), str(wav), f"grpc://{server['grpc']}"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    printed = [line for line in r.stdout.splitlines() if line.startswith("frame ")]
    assert [int(line.split()[1]) for line in printed] == list(range(0, owed(speech), 10))
