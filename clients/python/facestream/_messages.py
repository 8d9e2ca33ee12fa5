"""The facestream.v1 message classes, built at import from the compiled .proto
(`_schema.py`) in a descriptor pool of their own, so they never clash with stubs an
application generated itself."""

from __future__ import annotations

import base64

from google.protobuf import descriptor_pb2, descriptor_pool

from ._schema import FILE_DESCRIPTOR

_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(descriptor_pb2.FileDescriptorProto.FromString(base64.b64decode(FILE_DESCRIPTOR)))


def _message(name: str):
    descriptor = _POOL.FindMessageTypeByName(f"facestream.v1.{name}")
    try:
        from google.protobuf.message_factory import GetMessageClass
        return GetMessageClass(descriptor)
    except ImportError:  # protobuf before 4.21
        from google.protobuf import message_factory
        return message_factory.MessageFactory(_POOL).GetPrototype(descriptor)


AnimateRequest = _message("AnimateRequest")
AnimateResponse = _message("AnimateResponse")
SessionConfig = _message("SessionConfig")
OutputControls = _message("OutputControls")
ListModelsRequest = _message("ListModelsRequest")
ListModelsResponse = _message("ListModelsResponse")


def enum_value(enum: str, name: str) -> int:
    return _POOL.FindEnumTypeByName(f"facestream.v1.{enum}").values_by_name[name].number


def enum_name(enum: str, number: int) -> str:
    return _POOL.FindEnumTypeByName(f"facestream.v1.{enum}").values_by_number[number].name


ANIMATE = "/facestream.v1.FaceAnimation/Animate"
LIST_MODELS = "/facestream.v1.FaceAnimation/ListModels"
