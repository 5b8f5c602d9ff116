"""The server side: ``evtool serve`` (KServe v2 over HTTP: the middle part, stream and block modes,
batching, admission limits), the map (COLMAP via pycolmap) and the localizer (retrieval, matching,
PnP-RANSAC).

It never imports :mod:`runtime.device` (tests/test_dependency_rule.py): the server holds no device
code, so no device secret can reach it through an import.
"""
