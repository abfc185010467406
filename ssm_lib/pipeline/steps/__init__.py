"""One module per stage: its parameters, its per-sample job and the datasets it writes, from the
library's results (Kedro's nodes: the glue between pure functions and the registry)."""
