"""The bench: what every controller step costs (`mpclab bench`). See README.md beside this file.

Modules: :mod:`.protocol` (step counts, targets), :mod:`.scenarios` (the moves),
:mod:`.variants` (controller x method x QP back end), :mod:`.runner` (the timed closed loops),
:mod:`.dompc` (the do-mpc peer), :mod:`.memory` (peak RSS in worker processes),
:mod:`.table` (the printed table), :mod:`.baseline` (record, load, regression check),
:mod:`.cli` (`mpclab bench`, ``python -m mpclab.bench``).
"""
