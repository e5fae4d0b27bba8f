"""The evidence (issue 13): the paper's experiments (section 6) with baselines, computed by one
metric code (:mod:`.experiments`), drawn (:mod:`.figures`) and written as a self-contained
HTML page with the same tables as Markdown and JSON (:mod:`.page`). CLI: ``tailorme report``.
"""
