"""What the commands compute and notebooks call: the paper's scenario
(:mod:`~auvjax.experiments.paper`), the Monte Carlo (:mod:`~auvjax.experiments.montecarlo`), the
studies of realistic conditions (:mod:`~auvjax.experiments.studies`) and the performance workload
(:mod:`~auvjax.experiments.bench`). Each writes its result files through :mod:`auvjax.io`; the
command line (:mod:`auvjax.cli`) only parses arguments and prints."""
