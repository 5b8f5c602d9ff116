"""Evaluation: reconstruction quality (``recon``), maps of a scene (``reference_map``), localization
(``localize``), the paper's tables (``table``) and their classical baselines (``baselines``)."""
