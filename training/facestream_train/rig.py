"""Output channels: the 46 FaceWarehouse-order expression weights and the rotation."""

FACEWAREHOUSE_46 = [
    "EyeBlink_L", "EyeBlink_R", "EyeSquint_L", "EyeSquint_R", "EyeDown_L", "EyeDown_R",
    "EyeIn_L", "EyeIn_R", "EyeOpen_L", "EyeOpen_R", "EyeOut_L", "EyeOut_R", "EyeUp_L",
    "EyeUp_R", "BrowsD_L", "BrowsD_R", "BrowsU_C", "BrowsU_L", "BrowsU_R", "JawOpen",
    "LipsTogether", "JawLeft", "JawRight", "JawFwd", "LipsUpperUp_L", "LipsUpperUp_R",
    "LipsLowerDown_L", "LipsLowerDown_R", "LipsUpperClose", "LipsLowerClose", "MouthSmile_L",
    "MouthSmile_R", "MouthDimple_L", "MouthDimple_R", "LipsStretch_L", "LipsStretch_R",
    "MouthFrown_L", "MouthFrown_R", "MouthPress_L", "MouthPress_R", "LipsPucker", "LipsFunnel",
    "MouthLeft", "MouthRight", "ChinLowerRaise", "ChinUpperRaise",
]
assert len(FACEWAREHOUSE_46) == 46
INDEX = {name: i for i, name in enumerate(FACEWAREHOUSE_46)}

ROTATION_PARAMS = ["qx", "qy", "qz"]
"""The 3 free parameters of the head rotation: the vector part of a unit quaternion
(w = sqrt(1 - x^2 - y^2 - z^2) >= 0), in the head frame: x pitch (nod), y yaw, z roll."""
