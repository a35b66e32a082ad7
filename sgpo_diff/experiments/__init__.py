"""Experiments over many runs: ``sweep`` trains algorithms x envs x seeds (locally or on Ray, resumable) and
``report`` turns run directories into Figure-5-style plots and tables."""
