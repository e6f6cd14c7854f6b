"""Reports of finished experiments: the paper's Figs. 13–16 drawn from a log
(:mod:`.figures`), read from a log directory or file (:mod:`.source`), cached beside the log
(:mod:`.cache`)."""
