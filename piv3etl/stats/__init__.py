"""Dataset statistics from the store: mergeable partials (``partials``), chunk-streamed measurement
(``measure``), the run (``run``), summary tables (``summary``) and figures (``plots``)."""
