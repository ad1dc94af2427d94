"""Files and figures: atomic result writers with run metadata (:mod:`~auvjax.io.results`), the
figures of the commands and notebooks (:mod:`~auvjax.io.plots`), and vehicle presets as TOML
text (:mod:`~auvjax.io.presets`)."""
