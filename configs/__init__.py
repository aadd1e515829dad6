"""Hydra configs, shipped as a package so that a non-editable install finds them (``pkg://configs``)."""
