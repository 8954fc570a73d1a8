"""Reporting: the run report (:mod:`.report`), shared figures (:mod:`.figures`), and the paper's
tables with our rows (:mod:`.tables`, ``python -m affordvla.tables``)."""
