"""The world and what is measured in it, below every other layer: plain data
(:mod:`.state`), array helpers (:mod:`.arrays`), communication graphs (:mod:`.graph`),
neighbour lists (:mod:`.spatial`), the heading-rate and speed limits of eq. (14)
(:mod:`.limits`), the Pymunk world with its contact ledger and swept audit (:mod:`.world`,
the only pymunk importer), the metrics (:mod:`.metrics`), the verdict (:mod:`.verdict`),
the event kinds as data (:mod:`.events`) and the recorder interface (:mod:`.recorder`).
Nothing here imports another layer of the package."""
