// Audio thread: hands the first input channel to the page in 128-sample blocks, each with
// the context's sample frame it starts at (so the page can cut a file's audio exactly
// where the file begins).
class Capture extends AudioWorkletProcessor {
  process(inputs) {
    const channel = inputs[0] && inputs[0][0];
    if (channel && channel.length) this.port.postMessage({ samples: channel.slice(0), frame: currentFrame });
    return true;
  }
}
registerProcessor("facestream-capture", Capture);
