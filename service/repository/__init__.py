"""The model repository: several models and versions in one service, loaded, swapped and retired while it serves.

`policy` (which versions of a model to serve: Triton's version_policy), `config` (a model's Triton-style
configuration), `states` (READY / UNAVAILABLE / LOADING / UNLOADING with a reason), `watch` (when a file has
stopped changing). The layout on disk is `service.protocol.repository` (the trainer writes it too).
"""
