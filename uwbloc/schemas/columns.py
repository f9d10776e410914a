"""Unit and description of every Parquet column, written into each field's metadata
(``unit``, ``description``; :func:`annotate`, called by :func:`uwbloc.io.parquet.write_table`).

``COLUMNS`` documents a column name once for every table that has it; ``TABLES`` overrides
it where a table means something else by the same name. Units: ``m``, ``s``, ``m/s``,
``m^2``, ``rad``, ``ticks`` (device clock ticks), ``1`` (dimensionless number), ``""``
(text, ids, flags). ``tests/test_schema_metadata.py`` checks that every column of every
schema is documented and that the metadata survives a write and a read (pyarrow and polars).
"""

from __future__ import annotations

import pyarrow as pa

UNIT = b"unit"
DESCRIPTION = b"description"

COLUMNS: dict[str, tuple[str, str]] = {
    # ids and bookkeeping
    "set_index": ("", "measurement set number (one distance message of one tag), 0.. across the experiment's raw files"),
    "tag": ("", "tag (mobile node) id"),
    "node": ("", "anchor (fixed node) id"),
    "algorithm": ("", "localization algorithm (or 'config' for configured anchor positions)"),
    "source": ("", "raw file the row comes from, as named in experiment.toml"),
    "line": ("", "1-based line (or message) number in the source file"),
    "slot": ("1", "poll order of the node within its set, 1..n_slots"),
    "n_slots": ("1", "number of nodes polled in the set"),
    "method": ("", "how the distance was obtained: reported, ss-twr, ds-twr, sds-twr"),
    "valid": ("", "true when the row is usable; false rows keep a reason"),
    "reason": ("", "why the row is invalid or rejected (null when valid)"),
    "status": ("", "per-row outcome code (see the table's documentation)"),
    "raw": ("", "the raw bytes of the rejected line, unchanged"),
    "detail": ("", "human-readable detail of the rejection"),
    # times
    "t": ("s", "estimate time (UWB clock)"),
    "t_package": ("s", "host receive time of the measurement set"),
    "t_node": ("s", "measurement time of this range (slot rule of the stamp stage)"),
    "t_truth": ("s", "the same instant on the ground-truth clock (t + clock offset)"),
    # distances
    "distance_m": ("m", "range (corrected by the calibration from the apply stage on)"),
    "distance_raw_m": ("m", "range as logged, before the calibration"),
    "sigma_m": ("m", "range standard deviation"),
    "true_distance_m": ("m", "distance from the true antenna position to the anchor"),
    "residual_m": ("m", "range minus the true distance"),
    "innovation_m": ("m", "range minus its prediction from the prior state"),
    "weight": ("1", "robust weight of the range in the update (1 = full)"),
    "used": ("", "true when the range entered the update"),
    # positions, velocities, covariances
    "x": ("m", "east / x position, world frame"),
    "y": ("m", "north / y position, world frame"),
    "z": ("m", "height / z position, world frame (2D: the tag height or 0)"),
    "vx": ("m/s", "velocity along x"),
    "vy": ("m/s", "velocity along y"),
    "vz": ("m/s", "velocity along z"),
    "cov_xx": ("m^2", "position covariance xx"),
    "cov_xy": ("m^2", "position covariance xy"),
    "cov_xz": ("m^2", "position covariance xz"),
    "cov_yy": ("m^2", "position covariance yy"),
    "cov_yz": ("m^2", "position covariance yz"),
    "cov_zz": ("m^2", "position covariance zz"),
    "cov_vxvx": ("m^2/s^2", "velocity variance x"),
    "cov_vyvy": ("m^2/s^2", "velocity variance y"),
    "cov_vzvz": ("m^2/s^2", "velocity variance z"),
    "nis": ("1", "normalised innovation squared of the set (sum over its used ranges)"),
    "nis_dof": ("1", "number of scalar innovations in nis"),
    "n_used": ("1", "ranges used"),
    "n_rejected": ("1", "ranges rejected (gated or down-weighted)"),
    "smoothed": ("", "true for smoother output"),
    "known": ("", "true when the anchor position is configured as known"),
    "estimated": ("", "true when this algorithm estimated the anchor position"),
    # errors
    "error_m": ("m", "position error norm (2D or 3D as scored)"),
    "ex": ("m", "position error along x (estimate minus truth)"),
    "ey": ("m", "position error along y"),
    "ez": ("m", "position error along z (0 when scored in 2D)"),
    "vel_error_mps": ("m/s", "velocity error norm"),
    "truth_x": ("m", "true antenna x at t (interpolated, lever arm applied)"),
    "truth_y": ("m", "true antenna y at t"),
    "truth_z": ("m", "true antenna z at t"),
    "true_x": ("m", "configured (surveyed) anchor x"),
    "true_y": ("m", "configured anchor y"),
    "true_z": ("m", "configured anchor z"),
    # tuning, bounds
    "q_factor": ("1", "process noise scale of the grid point"),
    "r_factor": ("1", "measurement noise scale of the grid point"),
    "rmse_m": ("m", "position RMSE against the truth"),
    "loglik": ("1", "log-likelihood of the innovations (natural log)"),
    "nis_per_dof": ("1", "mean NIS per degree of freedom (1 when consistent)"),
    "criterion": ("", "tuning criterion"),
    "best": ("", "true for the chosen grid point"),
    "form": ("", "filter form of the bound (normal or separated)"),
    "bound_mse_m2": ("m^2", "posterior Cramer-Rao bound of the position mean squared error"),
    # calibration
    "direction": ("", "fit direction: true_from_meas or meas_from_true"),
    "a1": ("1", "calibration scale a1 (d_true = a1 * d_meas + a2)"),
    "a2_m": ("m", "calibration offset a2"),
    "a1_se": ("1", "standard error of a1"),
    "a2_se_m": ("m", "standard error of a2"),
    "r2": ("1", "coefficient of determination of the fit"),
    "n_points": ("1", "true distances in the fit"),
    "n_samples": ("1", "ranges in the fit"),
    "d_min_m": ("m", "smallest true distance of the fit"),
    "d_max_m": ("m", "largest true distance of the fit"),
    "fit_valid": ("", "true when the fit is usable"),
    "fit_reason": ("", "why the fit is not usable (null when valid)"),
    "sigma_normal_m": ("m", "range standard deviation from a normal fit"),
    "sigma_model": ("", "range sigma model: constant or linear in distance"),
    "sigma_b0_m": ("m", "sigma model intercept"),
    "sigma_b1": ("1", "sigma model slope (m per m)"),
    "sigma_floor_m": ("m", "lower bound applied to the sigma model"),
    "sigma_aic_constant": ("1", "AIC of the constant sigma model"),
    "sigma_aic_linear": ("1", "AIC of the linear sigma model"),
    "sigma_valid": ("", "true when the sigma model is usable"),
    "sigma_reason": ("", "why the sigma model is not usable (null when valid)"),
    "point": ("1", "index of the true distance (static run) in the calibration"),
    "d_true_m": ("m", "true distance of the static run"),
    "n": ("1", "number of samples"),
    "trimmed_mean_m": ("m", "trimmed mean of the ranges"),
    "mean_m": ("m", "mean of the ranges"),
    "median_m": ("m", "median of the ranges"),
    "std_m": ("m", "standard deviation of the ranges"),
    "mad_m": ("m", "median absolute deviation of the ranges"),
    "bias_m": ("m", "mean range minus the true distance"),
    "normality_test": ("", "name of the normality test"),
    "normality_stat": ("1", "normality test statistic"),
    "normality_p": ("1", "normality test p-value"),
    # two-way ranging
    "poll_tx": ("ticks", "poll transmit timestamp (device clock)"),
    "poll_rx": ("ticks", "poll receive timestamp"),
    "resp_tx": ("ticks", "response transmit timestamp"),
    "resp_rx": ("ticks", "response receive timestamp"),
    "final_tx": ("ticks", "final transmit timestamp (DS/SDS-TWR)"),
    "final_rx": ("ticks", "final receive timestamp"),
    "tof_s": ("s", "time of flight"),
    "delay_ticks": ("ticks", "fitted antenna delay"),
    "std_err_ticks": ("ticks", "standard error of the antenna delay"),
    "n_outliers": ("1", "exchanges rejected as outliers in the fit"),
    "rms_residual_m": ("m", "RMS range residual after the fit"),
    "methods": ("", "TWR methods the fit used"),
    "std_x_m": ("m", "standard deviation of x"),
    "std_y_m": ("m", "standard deviation of y"),
}

TABLES: dict[str, dict[str, tuple[str, str]]] = {
    "quarantine": {"reason": ("", "machine-readable reason code of the rejection"),
                   "line": ("", "1-based line (or message) number of the rejected input")},
    "truth_track": {"t": ("s", "truth sample time on the UWB clock (truth time - clock offset)"),
                    "t_truth": ("s", "truth sample time on its own clock"),
                    "x": ("m", "true antenna x (lever arm applied)"), "y": ("m", "true antenna y"),
                    "z": ("m", "true antenna z"), "vx": ("m/s", "true velocity x"),
                    "vy": ("m/s", "true velocity y"), "vz": ("m/s", "true velocity z")},
    "errors": {"x": ("m", "estimated x"), "y": ("m", "estimated y"), "z": ("m", "estimated z"),
               "status": ("", "ok, outside_truth (outside the truth's span) or truth_gap")},
    "range_residuals": {"t": ("s", "range time (UWB clock)"),
                        "status": ("", "truth association: ok, outside_truth or truth_gap")},
    "anchor_errors": {"x": ("m", "estimated anchor x"), "y": ("m", "estimated anchor y"),
                      "z": ("m", "estimated anchor z"), "error_m": ("m", "anchor position error norm")},
    "anchors": {"x": ("m", "anchor x (configured or estimated)"), "y": ("m", "anchor y"), "z": ("m", "anchor z"),
                "error_m": ("m", "estimated minus configured position, norm (when both exist)")},
    "ranges_used": {"status": ("", "used, missing, gated, downweighted, not_processed or anchor_unknown"),
                    "reason": ("", "why the range was not used (the upstream reason for invalid ranges)")},
    "pcrlb": {"t": ("s", "time of the set on the true trajectory")},
    "tuning": {"rmse_m": ("m", "position RMSE of the grid point against the truth (NaN without truth)")},
    "calibration": {"rmse_m": ("m", "RMS residual of the fit"), "sigma_m": ("m", "range standard deviation (model at the fit's mean distance)"),
                    "valid": ("", "true when fit and sigma model are both usable")},
    "calib_stats": {"n_used": ("1", "samples used after trimming"), "residual_m": ("m", "point minus the fitted line"),
                    "sigma_normal_m": ("m", "standard deviation from a normal fit of the point's ranges")},
    "antenna_delays": {"n": ("1", "exchanges in the fit")},
    "twr": {"distance_m": ("m", "distance from the timestamps (speed of light times tof_s)")},
    "survey_anchors": {"x": ("m", "surveyed anchor x (survey frame: the known anchors' or the convention's)"),
                       "y": ("m", "surveyed anchor y"), "known": ("", "true when the position was kept as known"),
                       "rows_used": ("1", "anchor-to-anchor ranges of this anchor in the final fit")},
    "survey_rows": {"tag": ("", "the ranging anchor (logged as the tag)"), "node": ("", "the anchor ranged to"),
                    "used": ("", "true when the row entered the final fit (false: unusable or rejected)"),
                    "residual_m": ("m", "range minus the surveyed distance")},
}


def doc(table: str, column: str) -> tuple[str, str] | None:
    """(unit, description) of a column of a table (by the schema name given to write_table)."""
    return TABLES.get(table, {}).get(column) or COLUMNS.get(column)


def annotate(schema: pa.Schema, table: str) -> pa.Schema:
    """``schema`` with ``unit`` and ``description`` in each documented field's metadata
    (other field metadata kept; undocumented fields unchanged)."""
    fields = []
    for f in schema:
        d = doc(table, f.name)
        if d is None:
            fields.append(f)
            continue
        md = dict(f.metadata or {})
        md[UNIT], md[DESCRIPTION] = d[0].encode(), d[1].encode()
        fields.append(f.with_metadata(md))
    return pa.schema(fields, metadata=schema.metadata)


def column_docs(schema: pa.Schema) -> dict[str, dict[str, str]]:
    """``{column: {"unit": ..., "description": ...}}`` read back from a schema's fields."""
    out = {}
    for f in schema:
        md = f.metadata or {}
        if UNIT in md or DESCRIPTION in md:
            out[f.name] = {"unit": md.get(UNIT, b"").decode(), "description": md.get(DESCRIPTION, b"").decode()}
    return out
