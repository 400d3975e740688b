"""The pieces of the reference service (`python -m slapjax.export.serve`, documented there).

Modules: `app` (the FastAPI routes and the model's life), `inputs` (request bodies, images
and limits), `batcher` (dynamic batching and the text cache), `answers` (regions, modes and
task obstacles as JSON), `metrics` (Prometheus). None of them imports JAX; torch is imported
only when the model loads.
"""
