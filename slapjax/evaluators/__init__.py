"""Evaluating a trained SLAP run, one file per measurement (the paper's Sec. IV-V).

    common        pair cells, summaries, tests, method names and colours, figure saving
    records       the dataset's records and their image/text embeddings, computed once
    methods       SLAP runs (the E_V-frozen ablation is one) and the CLIP-NN baseline
    grounding     affordance grounding: which of three tasks is done here
    localization  task localization (Table I): d_F per cell, per kitchen, paired t-tests
    novel_views   Table I's cells on the views a robot has (rendered, or moving frames)
    rephrasing    rephrasing stability: spread of the predictions over phrasings
    finetune      per-scene fine-tuning on one demonstration (Table III)
    modes         tasks done in more than one place: K = 1 against a mixture run
    maps          top-down maps of a few images' predictions over the kitchen
    report        evaluate(): every section, then report.json and report.md

Each section module has `compute(ctx, report)`, `plot(ctx, report)` and
`markdown(report)`; `report.SECTIONS` lists them in report order. The command
is `python -m slapjax eval` (`slapjax.evaluate`).
"""
