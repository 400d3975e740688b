"""Navigation helpers shared by the tests: episodes in one kitchen (test_navigation,
test_headings_nav) and the checks of navigation reports (test_navigation, test_smoke)."""

from slapjax import navigation


def kitchen_episodes(model, kitchen, tasks, *, episodes: int = 5, seed: int = 0, **options):
    """`navigation.run_episodes` in one kitchen, the camera 1.6 m up, 8-pixel views drawn by
    the model's own `render`, no progress bar; `options` are run_episodes' own."""
    return navigation.run_episodes(
        model,
        {kitchen.key: kitchen},
        {kitchen.key: 1.6},
        tasks,
        episodes=episodes,
        seed=seed,
        image_size=8,
        render=model.render,
        progress=False,
        **options,
    )


CELL_FIELDS = ("episodes", "success", "spl", "pred_error", "collisions")


def check_table(report: dict, views: list[int], episodes: int) -> None:
    """navigation.json of `navigate --table`: the four cells per number of views, each with
    its episodes, success, SPL and prediction error."""
    assert list(report["tables"]) == [str(n) for n in views]
    for n in views:
        cells = report["tables"][str(n)]
        assert sorted(cells) == ["seen_free", "seen_station", "unseen_free", "unseen_station"]
        for name, cell in cells.items():
            assert (cell["tasks"], cell["start"], cell["look_around"]) == (*name.split("_"), n)
            for field in CELL_FIELDS:
                assert cell[field] is not None, (n, name, field)
            assert cell["episodes"] == episodes and 0 <= cell["success"] <= 1
            assert 0 <= cell["spl"] <= cell["success"] and cell["pred_error"] >= 0
            assert ("paired_with_one_view" in cell) == (n != 1 and 1 in views)
