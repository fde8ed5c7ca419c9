"""Analysis: the statistics both the pipeline stages and the report read (bootstrap intervals and
paired tests, a model's results over its seeds, the comparison of every model with every other).

Beneath :mod:`carfollow.pipeline` and :mod:`carfollow.report`, above the models (the comparison
rolls out the fitted policies per period on pooled data)."""
