"""A Pipecat pipeline that animates a WAV file as if a TTS service had spoken it:

    python3 examples/pipecat_wav.py speech16k.wav grpc://127.0.0.1:50051

In a real bot, put `FacestreamAnimator` right after the TTS service (its audio goes on
to the output transport unchanged) and pass `rtvi=True` to send the face frames to the
web client as RTVI server messages.
"""

import asyncio
import sys
import wave

from pipecat.frames.frames import EndFrame, TTSAudioRawFrame, TTSStartedFrame, TTSStoppedFrame
from pipecat.pipeline.pipeline import Pipeline
from pipecat.pipeline.worker import PipelineWorker
from pipecat.processors.frame_processor import FrameDirection, FrameProcessor
from pipecat.workers.runner import WorkerRunner

from facestream.pipecat import FaceAnimationFrame, FacestreamAnimator


class PrintFaces(FrameProcessor):
    """Where an avatar renderer would go: prints every 10th face frame."""

    async def process_frame(self, frame, direction: FrameDirection):
        await super().process_frame(frame, direction)
        if isinstance(frame, FaceAnimationFrame) and frame.index % 10 == 0:
            print(f"frame {frame.index:4d} t={frame.timestamp:5.2f}s jawOpen={frame.weights['jawOpen']:.2f} "
                  f"mouthClose={frame.weights['mouthClose']:.2f}", flush=True)
        await self.push_frame(frame, direction)


async def main(path: str, target: str) -> None:
    with wave.open(path) as w:
        rate, channels, pcm = w.getframerate(), w.getnchannels(), w.readframes(w.getnframes())
    chunk = rate // 50 * 2 * channels  # 20 ms of 16-bit audio
    worker = PipelineWorker(Pipeline([FacestreamAnimator(target, rig="arkit_52"), PrintFaces()]))
    await worker.queue_frame(TTSStartedFrame())
    for i in range(0, len(pcm), chunk):
        await worker.queue_frame(TTSAudioRawFrame(audio=pcm[i:i + chunk], sample_rate=rate, num_channels=channels))
    await worker.queue_frames([TTSStoppedFrame(), EndFrame()])
    await WorkerRunner(handle_sigint=False).run(worker)


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "grpc://127.0.0.1:50051"))
