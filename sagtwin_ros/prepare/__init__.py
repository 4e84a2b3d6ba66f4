"""``sagtwin prepare``: filter a historian CSV into 30-s training and test sets (paper section 2.2).

The paper filtered 6 months of 5-s data on four criteria (SAG in operation, feed above the
operational minimum, solids above the operational minimum, expert system online), took a moving
median of 6 contiguous samples (30-s instants), and used the largest resulting contiguous set as
the training set and the next largest as the test set. Here, with ``config/prepare.yaml``, for a
mill of any scale (no threshold assumes the reference mill's numbers):

1. **Outliers.** With ``valid_ranges`` set, values outside their column's range become NaN
   (``out_of_range_values``).
2. **Running.** ``mill_running == 1`` when that column exists; otherwise ``motor_power_kw >=
   running_power_fraction x`` the *on level*, the 90th percentile of the finite power samples
   (``running_rule``). The **operating point** is the median of each CV/MV over the running rows.
3. **Row criteria.** Running, ``feed_tph >=`` the feed minimum, ``solids_pct >=`` the solids
   minimum, ``expert_online == 1``. The minimums are ``feed_min_fraction`` / ``solids_min_fraction``
   times the operating point, or the absolute ``feed_min_tph`` / ``solids_min_pct`` when set
   (``thresholds``). A criterion whose column is absent is skipped (``skipped_criteria``). A blank
   flag fails (the state is not proven); a blank feed or solids value is a dropout, not a failure.
4. **Stops.** A run of not-running or below-feed-minimum rows lasting at least ``stop_min_s`` is a
   stop (``stops``); the rows from ``stop_margin_before_s`` before it begins to
   ``stop_margin_after_s`` after it ends fail as ``stop_transient`` (the ramp into a shutdown, the
   restart). Rows whose running state and feed are both unknown (blank) continue the state before
   them.
   **Feed deficits.** With a ``feed_sp_tph`` column, a run of rows with ``feed_tph < (1 -
   feed_deficit_fraction) x feed_sp_tph`` lasting at least ``feed_deficit_min_s`` (the feeder
   cannot deliver: ore starvation) is a feed deficit (``feed_deficits``); its rows fail as
   ``feed_starved`` (:func:`starved_mask`).
   **Upsets.** A run of running rows failing solids, feed-deficit or expert criteria lasting at
   least ``upset_min_s`` is an upset (``upsets``); the rows up to ``upset_margin_after_s`` after
   it fail as ``upset_recovery`` (:func:`upset_mask`): the mill recovering is not nominal.
5. **Constant columns.** A CV/MV with at least ``constant_min_fraction`` of its finite running
   samples within ``constant_tolerance_fraction x |median|`` of its running median (the speed of a
   fixed-speed mill) is constant (``constant_columns``): not checked for stuck runs, written
   unchanged (no Hampel filter).
6. **Stuck sensors.** In each other column of ``stuck_columns`` a run of exactly repeated values
   lasting at least ``stuck_min_s`` (and ``stuck_min_samples`` samples) becomes NaN ("stuck").
7. **30-s median.** The sampling period is the median time step. Rows fall into windows
   ``floor(t / instant_s)`` aligned to the epoch; each column's window value is the median of its
   present samples (NaN ignored). For 5-s data that is the paper's moving median of 6 contiguous
   samples at 30-s instants; it also removes spikes of up to 2 samples in 6 (a window
   ``[1, 2, 3, 100, 4, 5]`` gives 3.5). 1, 10 and 15-s data give 30, 3 and 2 samples per window;
   data coarser than ``instant_s`` (e.g. 1 min) keep their own period as the instant (the summary's
   ``instant_s`` and text say so), with windows centred on the samples.
   The instant's time is the start of its window.
8. **Valid instants.** A window is valid when none of its rows fails a criterion (the setpoint and
   limit columns are medians too; the flags of a valid window are 1) and each CV/MV has at least
   ``min_samples_fraction`` of the expected samples present, so a dropout of a sample or two does
   not invalidate it.
9. **Segments.** Maximal runs of consecutive valid instants. A window failing a criterion always
   ends a segment; a gap (missing rows, or windows with too few samples) of up to
   ``max_bridged_gap_s`` between two valid instants is bridged by linear interpolation ("bridged");
   a longer gap ends the segment.
10. **Train / test.** The largest segment (ties: the earlier) is the training set, the next largest
    the test set. If enabled, a Hampel filter (centred window of ``hampel.window`` instants,
    ``hampel.n_sigmas`` scaled MADs) replaces outlying CV/MV instants of both by the local median.

Output (written to a temporary directory beside ``out`` and renamed into place, replacing an
existing ``out``): ``train.csv`` and ``test.csv`` in the historian schema (the columns present in
the input), ``train_raw.csv`` and ``test_raw.csv`` on the same instants (the 30-s medians before
the Hampel filter, NaN at bridged instants: the raw measurements an evaluation scores against),
``pool.csv`` (every segment except the test set, cleaned like ``train.csv``, in time order, each
a run of consecutive instants, two segments at least two instants apart: the mill model's
training pool, :func:`training_pool`) and ``summary.json`` (``"status": "ok"``). When filtering
leaves no valid instant or a single segment, ``out`` becomes a directory holding only
``summary.json`` with ``"status": "failed"``, the reason and every count, and the error names it;
:func:`dataset_status` tells the two apart.

Counting: ``dropped_rows`` partitions the rows that were not fully used by the first reason that
applies, in the order of :data:`DROP_REASONS`; for out_of_range, nan and stuck only that value is
left out of its window's median. ``nan_values`` and ``stuck_values`` count values per column among
the rows meeting all criteria; ``out_of_range_values`` counts values per column over all rows.

The parts, a module each: :mod:`~sagtwin_ros.prepare.config` (the keys), :mod:`~sagtwin_ros.prepare.blocks`
(vectorised building blocks), :mod:`~sagtwin_ros.prepare.criteria` (one mask per criterion),
:mod:`~sagtwin_ros.prepare.filter` (:func:`prepare_data`, in memory) and :mod:`~sagtwin_ros.prepare.command`
(``sagtwin prepare``, the data set directory); :mod:`~sagtwin_ros.prepare.base` holds their names.
"""

from __future__ import annotations

from sagtwin_ros.prepare.base import (
    CONFIG_NAME,
    DROP_REASONS,
    MAX_LISTED_STOPS,
    ON_LEVEL_QUANTILE,
    PROGRESS_MIN_BYTES,
    VALUE_COLUMNS,
)
from sagtwin_ros.prepare.blocks import (
    Windows,
    detect_period,
    hampel,
    make_windows,
    nanmedian_rows,
    stuck_mask,
)
from sagtwin_ros.prepare.command import (
    OUTPUT_FILES,
    POOL_FILE,
    dataset_status,
    qualification,
    require_dataset,
    run_prepare,
    training_pool,
)
from sagtwin_ros.prepare.config import (
    load_prepare_config,
)
from sagtwin_ros.prepare.criteria import (
    STOP_BRIDGE_S,
    PrepareFailed,
    PrepareResult,
    apply_valid_ranges,
    constant_columns,
    find_stops,
    running_state,
    starved_mask,
    transient_mask,
    upset_mask,
)
from sagtwin_ros.prepare.filter import (
    prepare_data,
    summary_text,
)
from sagtwin_ros.statistics import MAD_SCALE

__all__ = [
    "CONFIG_NAME",
    "DROP_REASONS",
    "MAD_SCALE",
    "MAX_LISTED_STOPS",
    "ON_LEVEL_QUANTILE",
    "OUTPUT_FILES",
    "POOL_FILE",
    "PROGRESS_MIN_BYTES",
    "PrepareFailed",
    "PrepareResult",
    "STOP_BRIDGE_S",
    "VALUE_COLUMNS",
    "Windows",
    "apply_valid_ranges",
    "constant_columns",
    "dataset_status",
    "detect_period",
    "find_stops",
    "hampel",
    "load_prepare_config",
    "make_windows",
    "nanmedian_rows",
    "prepare_data",
    "qualification",
    "require_dataset",
    "run_prepare",
    "running_state",
    "starved_mask",
    "stuck_mask",
    "summary_text",
    "training_pool",
    "transient_mask",
    "upset_mask",
]
