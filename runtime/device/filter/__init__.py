"""Sensor-level privacy filter (paper §Sensor-Level Privacy Protection, Appendix B).

The package: :mod:`~runtime.device.filter.config` (the settings and defaults),
:mod:`~runtime.device.filter.masks` (where it acts: one maker per mask),
:mod:`~runtime.device.filter.kernels` (the median, reflection and smoothing kernels),
:mod:`~runtime.device.filter.reference_code` (the published code's variant) and
:mod:`~runtime.device.filter.apply` (one block: mask, then filter or fill).

Input: one block volume ``E`` [T, H, W] (``T = unroll·B``, 50 bins by default). Output: a new
array of the same shape; the input is never modified.

Definitions (``k_t``, ``k_s`` are *full* window sizes, odd; DESIGN §3 notes that the paper's
text calls 13 and 23 half-sizes while Table A.3 lists them as filter sizes: we read them as
full sizes, defaults 13 and 23):

- **Temporal median** ``E_med(l, m, n) = median(E[l-h_t : l+h_t+1, m, n])``, ``h_t = k_t // 2``.
  At the block's ends the window is truncated to the bins that exist (an even count takes
  the mean of the two middle values, as ``numpy.median``).
- **Maximum reflection** ``E_ref(l, m, n) = E(l, 2m*-m, 2n*-n)`` where ``(m*, n*)`` is the
  location of the largest ``|E(l, ·, ·)|`` in the ``k_s x k_s`` window around ``(m, n)``,
  clipped to the sensor. Ties go to the first location in raster order (smallest row, then
  smallest column). A reflected location outside the sensor is clamped to the nearest pixel
  (border replication).
- **Blend mask** ``U(m, n) = 1`` where ``E_s(m, n) = sum_l |E(l, m, n)| > mu + sigma``, with mu and
  sigma (population std) over all H·W pixels of ``E_s``.
- ``E_blend = U·(E_med + E_ref)/2 + (1 - U)·E``.

Variants (``FilterConfig.variant``), each reproducing a row of the paper's tables:

=================  =========================================================  ===========
variant            averaged voxels / blending                                  table
=================  =========================================================  ===========
``paper``          (E_med + E_ref)/2 where U, E elsewhere                      Ours
``no-blend``       (E_med + E_ref)/2 everywhere                                A.3 "w/o Voxel Blending"
``no-median``      E_ref where U                                               ablation
``no-reflect``     E_med where U                                               ablation
``gaussian``       5x5x5 Gaussian (OpenCV's sigma for 5 taps, 1.1) where U      A.2
``mean``           5x5x5 box mean where U                                      A.2
``reference-code``  the published ``apply_voxel_weight`` as DESIGN §3 describes  (code)
                   it: 5x5 mean pre-filter, temporal median 5 (replicated
                   borders), patch flips around local maxima, U from
                   E_s > median + 1·MAD of the nonzero E_s dilated by 3x3
=================  =========================================================  ===========

The ``reference-code`` row follows DESIGN §3's step-by-step description of the published code;
its parameters are options.

**Where the filter acts** (``mask``): ``events`` (default) is each variant's own mask from
event density (above); ``faces`` replaces it, for every variant but ``no-blend``, by the
learned face mask of :mod:`runtime.device.face_mask` (an onnxruntime model, ``mask_model``; the
shipped one when empty), thresholded at ``mask_threshold`` and dilated by ``mask_dilate``;
``detector`` by the boxes of :mod:`runtime.device.face_detect` (MTCNN, trained on real faces,
on the block's integrated events; ``detect_*``); ``people`` (what :func:`default_filter` uses)
by those boxes and, under a still camera (:func:`event_spread`), the density mask dilated by
``mover_dilate`` (:func:`still_camera_movers`). Under a moving camera event-density masks
select the room about as often as faces (docs/privacy.md): the filter then blurs both.

**What goes inside the mask** (``fill``): ``filter`` (the variant's median, reflection and
blend), ``mean`` (each connected region's own mean per bin: :func:`fill_regions`, what
:func:`default_filter` uses: a face recogniser no longer knows a face the mask covers) or
``drop`` (zeros: no events there).

Non-finite input (NaN, inf) is refused with an EvtoolError; sensors up to 65534 x 32767.

Speed (``bench/sensor_filter.py``, docs/notebook/sensor-filter.md): the paper's sparse acceleration
(filter only where U = 1) is the default for the blended variants, where it is exact. The
median runs many masked pixels at once through a pruned sorting network (vector min/max; two
neighbouring full windows share all but one sample each, so one network serves both). The
maximum search packs |E| and the raster position into one 64-bit key whose maximum is the
raster-first argmax, takes separable window maxima of keys with a few vector max passes over
rows streamed through ring buffers, and finishes the column maximum only at masked pixels.
About 8 ms per 50x180x240 block on one core here, identical to the loop reference.
"""

from runtime.device.filter.apply import Filtered, blend_filter, fill_regions, filter_block, sensor_filter
from runtime.device.filter.config import (
    DEFAULT_MEDIAN,
    DEFAULT_MEMORY,
    DEFAULT_MIN_FACE,
    DEFAULT_MIRROR,
    DEFAULT_REFLECT,
    DEFAULT_TRACK,
    FACE_PREFILTER,
    FILLS,
    MASKS,
    SURE,
    VARIANTS,
    FilterConfig,
    default_filter,
    saved_filter,
)
from runtime.device.filter.kernels import max_reflection, selection_network, temporal_median
from runtime.device.filter.masks import (
    MASK_MAKERS,
    MaskInput,
    MaskMaker,
    blend_mask,
    block_mask,
    event_spread,
    mad_mask,
    still_camera_movers,
)
from runtime.device.filter.reference_code import reference_code_filter

__all__ = ["DEFAULT_MEDIAN", "DEFAULT_MEMORY", "DEFAULT_MIN_FACE", "DEFAULT_MIRROR", "DEFAULT_REFLECT",
           "DEFAULT_TRACK", "FACE_PREFILTER", "FILLS", "MASKS", "MASK_MAKERS", "SURE",
           "VARIANTS", "FilterConfig", "Filtered", "MaskInput", "MaskMaker", "blend_filter", "blend_mask",
           "block_mask", "default_filter", "event_spread", "fill_regions", "filter_block", "mad_mask",
           "max_reflection", "reference_code_filter", "saved_filter", "selection_network", "sensor_filter",
           "still_camera_movers", "temporal_median"]
