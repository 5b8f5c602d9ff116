"""The device side: events -> block voxels (windows, voxel grids, background-activity filter,
sensor filter, watermark) -> the front and rear of split inference -> images, and the client that
talks to the server (reconstruction and localization queries).

Light by rule (tests/test_dependency_rule.py): numpy, numba, onnxruntime, opencv and the standard
library; never torch, onnx, fastapi, uvicorn or pycolmap, and nothing from :mod:`runtime.server`.
"""
