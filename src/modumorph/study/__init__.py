"""The study: the paper's comparisons as one resumable, prioritised grid of training runs,
their zero-shot evaluations and the tables built from them (``modumorph study``)."""
