"""Many runs at once: a study's sweep (:mod:`.sweep`) on a process pool or a Dask cluster
(:mod:`.executors`, the only dask importer), controllers side by side (:mod:`.compare`),
the search for a scenario that breaks a protocol (:mod:`.falsify`, the only cma importer)
and the cost of a control step against the engine's floor (:mod:`.bench`)."""
