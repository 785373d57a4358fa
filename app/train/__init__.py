"""``tsmap train``: train or fine-tune TemporalStereo with the paper's recipe.

Schedule: single-pair steps first (``single_fraction`` of the run), then temporal windows of
``window`` frames run oldest first, the first W-1 without gradient in eval mode, only the
last supervised (the public code's scheme). Loss: depth.losses.stereo_loss (reference
weights). Optimiser: RMSprop, step decay x0.1 at ``decay_at`` fractions of the run,
gradient-norm clipping. Augmentation, drawn per sample: asymmetric chromatic changes
(brightness, contrast, gamma, saturation, separately per eye), random occluding patches on
the right image, random crops that shift the principal point.

Data: the synthetic world (random scenes and trajectories rendered on the fly), any
sequence a loader opens (KITTI raw with Velodyne disparity, TartanAir, generic folders...)
using its ground-truth disparity, and unlabeled video through a teacher: ``sgbm`` (OpenCV
SGBM with a left-right check) or ``dir:PATH``, a folder of KITTI-convention disparity PNGs
named ``NNNNNN.png`` by frame index. Any depth source becomes a teacher that way, e.g.
``tsmap run SEQ --depth ... --save-disparity`` writes exactly such a folder.

Precision (``--precision``): 'auto' trains with bf16 autocast where the CPU has AMX/AVX512-BF16
or the GPU supports bf16 (fp32 elsewhere): convolutions run in bf16 while the weights, the
optimiser, BatchNorm statistics, the losses and every float32 layer of the network (heads,
softmax logits, sampling positions; depth/blocks.py) stay float32. The model's weights are
stored channels-last, the layout the fast CPU kernels want.

Synthetic frames: rendering a frame costs more CPU than a small network's step, so each
rendered frame is stored once in an on-disk cache (``cache_dir``, keyed by scene, seed, size
and the other render settings) and read back whenever a window needs it again; augmentation is
drawn anew on every read. Training draws from ``synthetic_scenes`` scenes (seeds fixed by
``--seed``), so frames are reused across epochs. The cache stops growing at ``cache_max_gb``
or when the disk has less than ``CACHE_MIN_FREE_GB`` free (one message says which), and
training goes on rendering what is not stored.

Outputs in the training folder: ``train_log.csv`` (a row per logged step), ``val_log.csv``,
``curve.png``, checkpoints ``step_NNNNNN.pt`` and ``last.pt`` (tsmap format, loadable with
``--weights``), ``trainer_state.pt`` (optimiser, scheduler, RNG: ``--resume``), and
``train_config.yaml``.

Modules: :mod:`.config` (TrainConfig and its making from flags), :mod:`.cache` (the
rendered-frame cache), :mod:`.sources` (where windows come from), :mod:`.samples` (crop,
augmentation, tensors), :mod:`.trainer` (network, optimiser, a step, checkpoints),
:mod:`.validation` (the held-out scores) and :mod:`.loop` (the run and its logs).
"""

from .cache import CACHE_MIN_FREE_GB, FrameCache, default_cache_dir
from .config import TrainConfig, build_train_config
from .loop import train
from .samples import Sample, make_sample
from .sources import held_out_synthetic
from .trainer import Trainer

__all__ = ["CACHE_MIN_FREE_GB", "FrameCache", "Sample", "TrainConfig", "Trainer",
           "build_train_config", "default_cache_dir", "held_out_synthetic", "make_sample",
           "train"]
