"""Pictures and explorers: the thesis's figures, the HTML explorer and the trame app, drawn from
datasets (never from the registry or the pipeline)."""
