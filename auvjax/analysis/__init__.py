"""Post-processing numerics on rollouts: monitors folded into the scan carry
(:mod:`~auvjax.analysis.monitors`) and batch statistics with the definitions every report uses
(:mod:`~auvjax.analysis.statistics`). Pure numerics: no files, no command line, no figures."""
