"""Writes facestream/_schema.py: the repository's facestream.proto as a serialized
FileDescriptorProto, compiled by grpcio-tools' protoc (source info left out), which the
package builds its message classes from at import. Run it after changing the .proto;
tests/test_client.py fails while the two differ."""

import base64
import sys
import tempfile
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO_DIR = HERE.parents[1] / "proto" / "proto"
PROTO = "facestream/v1/facestream.proto"


def compiled() -> bytes:
    from google.protobuf import descriptor_pb2
    from grpc_tools import protoc
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "set.pb"
        rc = protoc.main(["protoc", f"-I{PROTO_DIR}", f"--descriptor_set_out={out}", PROTO])
        if rc != 0:
            raise SystemExit(f"protoc failed on {PROTO_DIR / PROTO}")
        fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    (f,) = fds.file
    return f.SerializeToString(deterministic=True)


def module_text(data: bytes) -> str:
    b64 = base64.b64encode(data).decode()
    lines = "\n".join(f'    "{chunk}"' for chunk in textwrap.wrap(b64, 88))
    return ('"""The repository\'s proto/proto/facestream/v1/facestream.proto, compiled: a serialized\n'
            'FileDescriptorProto in base64. Written by make_schema.py; do not edit."""\n\n'
            f"FILE_DESCRIPTOR = (\n{lines}\n)\n")


if __name__ == "__main__":
    target = HERE / "facestream" / "_schema.py"
    target.write_text(module_text(compiled()))
    print(f"wrote {target}", file=sys.stderr)
