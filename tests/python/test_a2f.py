"""The Audio2Face-3D-compatible endpoint against NVIDIA's own Python stubs (PyPI
nvidia-audio2face-3d and nvidia-ace): the same field numbers, and a whole clip the way
NVIDIA's client sends it, on the --a2f-addr listener."""

import threading

import grpc
from google.protobuf import descriptor_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc

from conftest import ROOT

from nvidia_ace import animation_pb2, audio_pb2, status_pb2
from nvidia_audio2face_3d import audio2face_pb2, audio2face_pb2_grpc, messages_pb2


def ours(tmp_path):
    """facestream's A2F .proto files as a FileDescriptorSet (parsed, never imported, so
    they do not collide with NVIDIA's in the descriptor pool)."""
    import importlib.resources
    from grpc_tools import protoc
    out = tmp_path / "a2f.pb"
    proto_dir = ROOT / "proto" / "proto"
    well_known = importlib.resources.files("grpc_tools") / "_proto"
    rc = protoc.main(["protoc", f"-I{proto_dir}", f"-I{well_known}", f"--descriptor_set_out={out}", "--include_imports",
                      str(proto_dir / "nvidia_audio2face_3d" / "audio2face.proto")])
    assert rc == 0
    fds = descriptor_pb2.FileDescriptorSet()
    fds.ParseFromString(out.read_bytes())
    # google/protobuf/any.proto comes with the imports; it is not ours to compare.
    fds = [f for f in fds.file if not f.package.startswith("google.")]
    return {f.package + "." + m.name: m for f in fds for m in f.message_type}, \
        {f.package + "." + e.name: e for f in fds for e in f.enum_type}, \
        [(f.package, s) for f in fds for s in f.service]


def theirs():
    msgs, enums, services = {}, {}, []
    for mod in (audio_pb2, animation_pb2, status_pb2, messages_pb2, audio2face_pb2):
        p = descriptor_pb2.FileDescriptorProto()
        mod.DESCRIPTOR.CopyToProto(p)
        msgs.update({p.package + "." + m.name: m for m in p.message_type})
        enums.update({p.package + "." + e.name: e for e in p.enum_type})
        services += [(p.package, s) for s in p.service]
    return msgs, enums, services


def shape(m):
    """What the wire depends on: every field's number, type, label and message type, and
    which are in a real oneof; nested messages and enums alike."""
    oneofs = [o.name for o in m.oneof_decl]
    fields = {f.name: (f.number, f.type, f.label, f.type_name,
                       oneofs[f.oneof_index] if f.HasField("oneof_index") and not f.proto3_optional else None,
                       f.proto3_optional)
              for f in m.field}
    return {"fields": fields, "nested": {n.name: shape(n) for n in m.nested_type},
            "enums": {e.name: [(v.name, v.number) for v in e.value] for e in m.enum_type},
            "map_entry": m.options.map_entry}


def test_our_protos_have_nvidias_field_numbers(tmp_path):
    our_msgs, our_enums, our_services = ours(tmp_path)
    their_msgs, their_enums, their_services = theirs()
    assert set(our_msgs) == set(their_msgs)
    for name in their_msgs:
        assert shape(our_msgs[name]) == shape(their_msgs[name]), name
    assert {k: [(v.name, v.number) for v in e.value] for k, e in our_enums.items()} == \
        {k: [(v.name, v.number) for v in e.value] for k, e in their_enums.items()}
    def methods(services):
        return {(pkg, s.name, m.name, m.input_type, m.output_type, m.client_streaming, m.server_streaming)
                for pkg, s in services for m in s.method}
    assert methods(our_services) == methods(their_services)
    assert ("nvidia_ace.services.a2f_controller.v1", "A2FControllerService", "ProcessAudioStream") in \
        {m[:3] for m in methods(our_services)}


def test_nvidia_stubs_drive_a_whole_clip_on_the_a2f_port(server, speech16k):
    pcm, n = speech16k
    done = threading.Event()

    def requests():
        yield messages_pb2.AudioWithEmotionStream(audio_stream_header=messages_pb2.AudioWithEmotionStreamHeader(
            audio_header=audio_pb2.AudioHeader(audio_format=audio_pb2.AudioHeader.AUDIO_FORMAT_PCM, channel_count=1,
                                               samples_per_second=16000, bits_per_sample=16),
            blendshape_params=messages_pb2.BlendShapeParameters(bs_weight_multipliers={"JawOpen": 0.5},
                                                                enable_clamping_bs_weight=True),
            emotion_post_processing_params=messages_pb2.EmotionPostProcessingParameters(emotion_strength=0.6)))
        for i in range(0, len(pcm), 3200):
            yield messages_pb2.AudioWithEmotionStream(audio_with_emotion=messages_pb2.AudioWithEmotion(
                audio_buffer=pcm[i:i + 3200]))
        yield messages_pb2.AudioWithEmotionStream(end_of_audio=messages_pb2.AudioWithEmotionStream.EndOfAudio())
        # Like NVIDIA's client: no half-close; the server must end the call by itself.
        done.wait(timeout=60)

    with grpc.insecure_channel(server["a2f"]) as ch:
        health = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
        stub = audio2face_pb2_grpc.A2FControllerServiceStub(ch)
        try:
            parts = list(stub.ProcessAudioStream(requests(), timeout=30))
        finally:
            done.set()
    kinds = [p.WhichOneof("stream_part") for p in parts]
    assert kinds[0] == "animation_data_stream_header"
    assert kinds[1] == "status" and parts[1].status.code == status_pb2.Status.INFO
    assert "emotion_post_processing_params" in parts[1].status.message
    assert kinds[-2:] == ["event", "status"]
    assert parts[-2].event.event_type == messages_pb2.END_OF_A2F_AUDIO_PROCESSING
    assert parts[-1].status.code == status_pb2.Status.SUCCESS
    header = parts[0].animation_data_stream_header
    names = list(header.skel_animation_header.blend_shapes)
    assert len(names) == 52 and names[0] == "EyeBlinkLeft" and names[17] == "JawOpen" and names[51] == "TongueOut"
    assert list(header.skel_animation_header.joints) == ["Head"]
    assert header.audio_header.samples_per_second == 16000
    anim = [p.animation_data for p in parts if p.WhichOneof("stream_part") == "animation_data"]
    frames = [a.skel_animation for a in anim if a.HasField("skel_animation")]
    assert len(frames) == -(-n * 30 // 16000)
    times = [f.blend_shape_weights[0].time_code for f in frames]
    assert times == sorted(times) and abs(times[1] - 1 / 30) < 1e-9
    for f in frames:
        w = f.blend_shape_weights[0].values
        assert len(w) == 52 and all(0 <= x <= 1 for x in w)
        assert w[17] <= 0.5 + 1e-6, "the JawOpen multiplier of 0.5"
        q = f.rotations[0].values[0]
        assert abs(q.real ** 2 + q.i ** 2 + q.j ** 2 + q.k ** 2 - 1) < 1e-5
    assert max(f.blend_shape_weights[0].values[17] for f in frames) > 0.1
    # What NVIDIA's client writes to out.wav: the audio echoed back, whole.
    echoed = b"".join(a.audio.audio_buffer for a in anim if a.HasField("audio"))
    assert echoed == pcm


TONGUE = ["TongueTipUp", "TongueTipDown", "TongueTipLeft", "TongueTipRight", "TongueRollUp", "TongueRollDown",
          "TongueRollLeft", "TongueRollRight", "TongueUp", "TongueDown", "TongueLeft", "TongueRight", "TongueIn",
          "TongueStretch", "TongueWide", "TongueNarrow"]


def test_a_header_as_nvidias_shipped_configs_send_it_is_taken(server, speech16k):
    """What `config_claire.yml` makes `a2f_3d.py` send: multipliers and offsets for the 52
    ARKit names in PascalCase and A2F's 16 tongue shapes, face parameters, post-processing
    parameters, unclamped weights. The tongue controls have no effect and are said once;
    the header lists the 52 that are sent."""
    pcm, n = speech16k
    done = threading.Event()
    with grpc.insecure_channel(server["a2f"]) as ch:
        stub = audio2face_pb2_grpc.A2FControllerServiceStub(ch)
        first = list(stub.ProcessAudioStream(iter([messages_pb2.AudioWithEmotionStream(
            audio_stream_header=messages_pb2.AudioWithEmotionStreamHeader(
                audio_header=audio_pb2.AudioHeader(channel_count=1, samples_per_second=16000, bits_per_sample=16)))]),
            timeout=30))
        names = list(first[0].animation_data_stream_header.skel_animation_header.blend_shapes)
        assert len(names) == 52

        def requests():
            yield messages_pb2.AudioWithEmotionStream(audio_stream_header=messages_pb2.AudioWithEmotionStreamHeader(
                audio_header=audio_pb2.AudioHeader(channel_count=1, samples_per_second=16000, bits_per_sample=16),
                face_params=messages_pb2.FaceParameters(float_params={"upperFaceStrength": 1.0, "lipOpenOffset": 0.0}),
                blendshape_params=messages_pb2.BlendShapeParameters(
                    bs_weight_multipliers={name: 1.0 for name in names + TONGUE},
                    bs_weight_offsets={name: 0.0 for name in names + TONGUE},
                    enable_clamping_bs_weight=False),
                emotion_post_processing_params=messages_pb2.EmotionPostProcessingParameters(emotion_contrast=1.0)))
            for i in range(0, len(pcm), 3200):
                yield messages_pb2.AudioWithEmotionStream(audio_with_emotion=messages_pb2.AudioWithEmotion(
                    audio_buffer=pcm[i:i + 3200]))
            yield messages_pb2.AudioWithEmotionStream(end_of_audio=messages_pb2.AudioWithEmotionStream.EndOfAudio())
            done.wait(timeout=60)

        try:
            parts = list(stub.ProcessAudioStream(requests(), timeout=30))
        finally:
            done.set()
    statuses = [p.status for p in parts if p.WhichOneof("stream_part") == "status"]
    assert [s.code for s in statuses] == [status_pb2.Status.INFO, status_pb2.Status.SUCCESS], statuses
    info = statuses[0].message
    assert all(t in info for t in TONGUE) and "face_params" in info, info
    assert list(parts[0].animation_data_stream_header.skel_animation_header.blend_shapes) == names
    frames = [p.animation_data.skel_animation for p in parts
              if p.WhichOneof("stream_part") == "animation_data" and p.animation_data.HasField("skel_animation")]
    assert len(frames) == -(-n * 30 // 16000)
    jaw = [f.blend_shape_weights[0].values[17] for f in frames]
    assert max(jaw) > 0.1 and min(jaw) < 0.05, "JawOpen moves with the speech"
