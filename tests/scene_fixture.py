"""The fake prepared scenes of the builder and input-pipeline tests (`data_pipeline.fake_scenes`,
where the benchmarks find them too)."""

from data_pipeline.fake_scenes import DEFAULT_TAKES, frame_colour, make_scene, write_scenes

__all__ = ["DEFAULT_TAKES", "frame_colour", "make_scene", "write_scenes"]
