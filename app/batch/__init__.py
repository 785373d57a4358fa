"""``tsmap batch``: many drives at once, one Ray task per drive.

Each task runs ``tsmap run`` for its drive in a fresh child process, so a crash or an OOM kill
of one drive cannot take its worker (or any other drive) down, and the child's own Ctrl-C
handling (finish the frame, save, mark the run partial) is the batch's. The run folder of
drive ``NAME`` is ``OUT/NAME/``, exactly what ``tsmap run SOURCE --out OUT/NAME`` writes; the
child's output goes to ``OUT/logs/NAME.log``. Run again on the same OUT, a batch skips the
drives that are complete and resumes the partial ones (``tsmap run --resume``).

The overview of the whole batch is ``OUT/batch.csv`` and ``OUT/batch.md`` (rewritten, each
atomically, whenever a drive ends) and ``OUT/batch.json`` (what a later batch needs: per drive
its status, reason, wall time, attempts and the node that ran it).

Modules: :mod:`.sources` (the drives and list files), :mod:`.child` (one drive on a worker),
:mod:`.report` (batch.csv, batch.md, batch.json) and :mod:`.driver` (the cluster and the
loop over the drives). Ray is imported only when a batch starts: ``tsmap run`` never imports
it.
"""

from .child import run_drive
from .driver import RAY_MISSING, default_workers, run_batch
from .report import COLUMNS, drive_summary, write_reports
from .sources import Drive, collect_drives

__all__ = ["COLUMNS", "RAY_MISSING", "Drive", "collect_drives", "default_workers",
           "drive_summary", "run_batch", "run_drive", "write_reports"]
