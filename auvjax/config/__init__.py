"""Scenario configuration: TOML files of sections, merged over built-in defaults, validated, and
turned into a closed loop.

The built-in default is the paper's scenario (docs/paper.md). :mod:`~auvjax.config.schema` holds
the machinery (a section is one frozen dataclass whose fields carry default, doc and check; the
registry; merging, dotted overrides, renamed keys, TOML output), :mod:`~auvjax.config.sections`
every built-in section in the order ``config show`` writes them, :mod:`~auvjax.config.realism`
the parsers of the realistic-condition sections, :mod:`~auvjax.config.build` the system, dtype
and monitors a config describes. Other packages add sections with :func:`register` (``tuning``
adds ``[tuning]``).
"""

from auvjax._toml import read_toml as read_toml
from auvjax.config.build import (
    build_controller as build_controller,
    build_regions as build_regions,
    build_system as build_system,
    build_vehicle as build_vehicle,
    dtype_of as dtype_of,
    initial_pose as initial_pose,
    monitor_spec as monitor_spec,
    settling_monitors as settling_monitors,
    sim_of as sim_of,
    summary_settings as summary_settings,
    v_rule as v_rule,
    v_tolerances_of as v_tolerances_of,
)
from auvjax.config.realism import (
    current_of as current_of,
    mismatch_of as mismatch_of,
    sensor_of as sensor_of,
)
from auvjax.config.schema import (
    _SECTIONS as _SECTIONS,
    KINDS as KINDS,
    Config as Config,
    Invalid as Invalid,
    Key as Key,
    RenamedKey as RenamedKey,
    Section as Section,
    _toml_value as _toml_value,
    config_to_toml as config_to_toml,
    defaults as defaults,
    keys as keys,
    merge as merge,
    parse as parse,
    parse_override as parse_override,
    register as register,
    replace as replace,
    sections as sections,
    to_table as to_table,
)
from auvjax.config.sections import (
    BUILTIN as BUILTIN,
    COMPENSATION_NAMES as COMPENSATION_NAMES,
    DTYPE_NAMES as DTYPE_NAMES,
    GAIN_NAMES as GAIN_NAMES,
    INNER_NAMES as INNER_NAMES,
    LAW_NAMES as LAW_NAMES,
    LEAKAGE_NAMES as LEAKAGE_NAMES,
    MAX_STEPS as MAX_STEPS,
    METHOD_NAMES as METHOD_NAMES,
    PAPER_ETA0 as PAPER_ETA0,
    PAPER_ETA_D as PAPER_ETA_D,
    apply_overrides as apply_overrides,
    builtin as builtin,
    config_from_args as config_from_args,
    load_config as load_config,
    n_steps as n_steps,
)
