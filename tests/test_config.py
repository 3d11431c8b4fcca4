"""The two configs (torchrl_swb/config.py): FilterConfig's validation and dict round trip,
SWBConfig.departures(), and checkpoints: version 2 round trip, version-1 migration, shipped files."""
import dataclasses
import json

import pytest
import torch

from torchrl_swb.config import DEPARTURES, FilterConfig, SWBConfig, migrate_v1_config
from torchrl_swb.model import SWBWorldModel

PAIRS = ("match_distance_scale_hidden", "imagination_velocity_std", "reentry_velocity_std")
#: a FilterConfig with every field away from its default (match_carried_first needs a match_exclusive model)
ALL_ON = FilterConfig(hidden_lineage="own", invisibility_counter=True, match_distance_scale=0.5,
                      match_distance_scale_hidden=(0.15, 1.0), match_unclaimed_bonus=5.0, match_unclaimed_radius=0.3,
                      match_carried_first=True, imagination_velocity_std=(0.02, 0.15), velocity_smoothing=0.8,
                      imagination_keeps_appearance=True, reentry_velocity_std=(0.3, 0.6), wrap_x=True,
                      clamp_position=True, visibility_from_match=True, max_hidden_steps=100)


# ------------------------------------------------------------------------------ FilterConfig
def test_all_on_really_sets_every_field():
    default = FilterConfig()
    assert all(getattr(ALL_ON, f.name) != getattr(default, f.name) for f in dataclasses.fields(FilterConfig))


@pytest.mark.parametrize("name", PAIRS)
def test_a_pair_is_built_from_a_number_or_taken_as_given(name):
    assert getattr(FilterConfig(), name) == (0.0, 0.0)  # off by default
    assert getattr(FilterConfig(**{name: 0.25}), name) == (0.25, 0.25)  # a number: both axes
    assert getattr(FilterConfig(**{name: 1}), name) == (1.0, 1.0)
    assert getattr(FilterConfig(**{name: (0.1, 0.4)}), name) == (0.1, 0.4)  # (x, y), in that order
    as_list = FilterConfig(**{name: [0.1, 0.4]})  # a list (a yaml block) becomes the same hashable tuple
    assert getattr(as_list, name) == (0.1, 0.4) and isinstance(getattr(as_list, name), tuple)
    assert as_list == FilterConfig(**{name: (0.1, 0.4)}) and hash(as_list) == hash(FilterConfig(**{name: (0.1, 0.4)}))
    assert FilterConfig(**{name: 0.3}) == FilterConfig(**{name: (0.3, 0.3)})
    assert getattr(FilterConfig(**{name: 0}), name) == (0.0, 0.0) == getattr(FilterConfig(**{name: (0, 0)}), name)


@pytest.mark.parametrize("name", PAIRS)
@pytest.mark.parametrize("bad", [(0.3, 0.0), (0.0, 0.3), (0.3, -0.1), -0.1, (-0.2, -0.2), (0.1, 0.2, 0.3), (0.1,),
                                 "wide", None, True, (float("nan"), 0.1)])
def test_a_half_zero_negative_or_malformed_pair_is_refused(name, bad):
    with pytest.raises(ValueError, match=name):
        FilterConfig(**{name: bad})
    with pytest.raises(ValueError, match=name):  # replace validates again
        FilterConfig().replace(**{name: bad})


@pytest.mark.parametrize("bad, match", [
    (dict(hidden_lineage="mine"), "hidden_lineage"), (dict(hidden_lineage="Own"), "hidden_lineage"),
    (dict(hidden_lineage=None), "hidden_lineage"),
    (dict(velocity_smoothing=1.0), "velocity_smoothing"), (dict(velocity_smoothing=-0.1), "velocity_smoothing"),
    (dict(velocity_smoothing=1.5), "velocity_smoothing"), (dict(velocity_smoothing="0.5"), "velocity_smoothing"),
    (dict(velocity_smoothing=True), "velocity_smoothing"),
    (dict(match_distance_scale=-1.0), "match_distance_scale"), (dict(match_distance_scale=True), "match_distance_scale"),
    (dict(match_distance_scale="0.5"), "match_distance_scale"),
    (dict(match_unclaimed_bonus=-5.0), "match_unclaimed_bonus"), (dict(match_unclaimed_radius=-0.2), "match_unclaimed_radius"),
    (dict(wrap_x=1), "wrap_x"), (dict(wrap_x="yes"), "wrap_x"), (dict(clamp_position=0), "clamp_position"),
    (dict(invisibility_counter=None), "invisibility_counter"), (dict(match_carried_first=1), "match_carried_first"),
    (dict(imagination_keeps_appearance="True"), "imagination_keeps_appearance"),
    (dict(visibility_from_match=1.0), "visibility_from_match"),
])
def test_bad_values_are_refused_naming_the_field(bad, match):
    with pytest.raises(ValueError, match=match):
        FilterConfig(**bad)
    with pytest.raises(ValueError, match=match):
        ALL_ON.replace(**bad)


def test_edges_of_the_ranges_are_accepted():
    assert FilterConfig(velocity_smoothing=0.0).velocity_smoothing == 0.0
    assert FilterConfig(velocity_smoothing=0.999).velocity_smoothing == 0.999
    assert FilterConfig(hidden_lineage="own").hidden_lineage == "own"
    assert FilterConfig(match_distance_scale=0, match_unclaimed_radius=0).match_unclaimed_radius == 0


def test_filter_config_is_frozen_and_replace_keeps_the_rest():
    fc = FilterConfig(wrap_x=True)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fc.wrap_x = False
    other = fc.replace(hidden_lineage="own")
    assert other.wrap_x and other.hidden_lineage == "own" and fc.hidden_lineage == "joint"
    assert other.replace(hidden_lineage="joint") == fc


def test_to_dict_from_dict_round_trip():
    for fc in (FilterConfig(), ALL_ON, FilterConfig(imagination_velocity_std=0.02, wrap_x=True)):
        d = fc.to_dict()
        assert set(d) == {f.name for f in dataclasses.fields(FilterConfig)}
        assert all(isinstance(d[k], list) and len(d[k]) == 2 for k in PAIRS)  # plain lists: yaml / json friendly
        back = FilterConfig.from_dict(json.loads(json.dumps(d)))
        assert back == fc and hash(back) == hash(fc)
    assert FilterConfig.from_dict({}) == FilterConfig()
    assert FilterConfig.from_dict({"wrap_x": True, "reentry_velocity_std": 0.3}) == FilterConfig(
        wrap_x=True, reentry_velocity_std=(0.3, 0.3))


def test_from_dict_refuses_unknown_names_listing_them_and_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown FilterConfig fields \['imagination_velocity_std_y', 'wrapx'\]") as err:
        FilterConfig.from_dict({"wrapx": True, "imagination_velocity_std_y": 0.1, "wrap_x": True})
    assert "known:" in str(err.value) and "'wrap_x'" in str(err.value)
    with pytest.raises(ValueError, match="compositing"):  # a deleted switch is not a filter field either
        FilterConfig.from_dict({"compositing": "sum"})
    with pytest.raises(ValueError, match="wrap_x"):  # a known name with a bad value is still validated
        FilterConfig.from_dict({"wrap_x": "no"})


def test_the_architecture_and_the_filter_share_no_field():
    arch = {f.name for f in dataclasses.fields(SWBConfig)}
    filt = {f.name for f in dataclasses.fields(FilterConfig)}
    assert not arch & filt
    for gone in ("what_from_glimpse", "dynamics_sees_visibility", "compositing", "match_distance_mix",
                 "match_what_scale", "matched_slot_visible", "imagination_velocity_std_y",
                 "match_distance_scale_hidden_y", "reentry_velocity_std_y"):
        assert gone not in arch | filt
    with pytest.raises(ValueError, match="unknown SWBConfig fields"):
        SWBConfig.from_dict({"wrap_x": True})  # moved to the FilterConfig
    with pytest.raises(TypeError):
        SWBConfig.tiny(hidden_lineage="own")


# ------------------------------------------------------------------------------ departures
#: a valid value other than the default (the paper's) for every departure of SWBConfig
DEPARTURE_VALUES = dict(slot_nms_radius=0.1, prior_velocity_max=0.2, prior_velocity_max_std=0.3,
                        background_posterior_reads_state=False, background_grid=2, visibility_signal="flip",
                        match_collision_penalty=4.0, match_collision_radius=0.1, new_id_log_prior=-7.0,
                        match_exclusive=True, null_slot_invisible=True, prior_velocity_components=3,
                        appearance_clock_dim=8, branch_motion=4)


def test_departures_value_table_covers_every_departure():
    assert set(DEPARTURE_VALUES) == set(DEPARTURES)
    assert set(DEPARTURES) <= {f.name for f in dataclasses.fields(SWBConfig)}


def test_departures_of_the_papers_config_and_presets_are_none():
    for cfg in (SWBConfig(), SWBConfig.sprites(), SWBConfig.maze(), SWBConfig.foodchase(), SWBConfig.tiny(),
                SWBConfig.tiny(sigma=0.2, num_files=5, object_permanence=False, use_glimpse=False, background=True)):
        assert cfg.departures() == {}


@pytest.mark.parametrize("name", sorted(DEPARTURE_VALUES))
def test_departures_names_exactly_the_one_that_is_on(name):
    value = DEPARTURE_VALUES[name]
    assert SWBConfig.tiny(**{name: value}).departures() == {name: value}
    # the same field set explicitly to its default is no departure
    default = {f.name: f.default for f in dataclasses.fields(SWBConfig)}[name]
    assert SWBConfig.tiny(**{name: default}).departures() == {}


def test_departures_names_every_one_that_is_on_and_nothing_else():
    cfg = SWBConfig.sprites(**DEPARTURE_VALUES, sigma=0.1, num_files=6, match_interaction=False)
    assert cfg.departures() == DEPARTURE_VALUES
    some = {k: DEPARTURE_VALUES[k] for k in ("match_exclusive", "new_id_log_prior", "background_posterior_reads_state")}
    assert SWBConfig.maze(**some).departures() == some


# ------------------------------------------------------------------------------ checkpoints
def _tiny_model(filter_config=None):
    torch.manual_seed(0)
    return SWBWorldModel(SWBConfig.tiny(match_exclusive=True, null_slot_invisible=True), filter_config)


def _v1_dict(arch: SWBConfig, **old) -> dict:
    """A version-1 config dict: the architecture plus old-style filter fields and the deleted
    switches at the values every shipped model used."""
    d = arch.to_dict()
    d["encoder_channels"] = list(d["encoder_channels"])
    d.update(what_from_glimpse=False, dynamics_sees_visibility=True, compositing="depth", match_distance_mix=0.0,
             match_what_scale=0.0, matched_slot_visible=False)
    d.update(old)
    return d


def _save_v1(path, model, config: dict):
    torch.save({"format": "torchrl_swb.SWBWorldModel", "version": 1, "config": config,
                "state_dict": model.state_dict()}, path)
    return path


def test_a_v2_checkpoint_round_trips_both_configs_and_the_weights(tmp_path):
    m = _tiny_model(ALL_ON)
    with torch.no_grad():
        m.prior.mlp[-1].bias.normal_()  # weights away from their initial values
    path = m.save(tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)
    assert raw["version"] == 2 and FilterConfig.from_dict(raw["filter_config"]) == ALL_ON
    loaded = SWBWorldModel.load(path)
    assert loaded.config == m.config and loaded.filter_config == ALL_ON
    sd, ld = m.state_dict(), loaded.state_dict()
    assert sd.keys() == ld.keys() and all(torch.equal(sd[k], ld[k]) for k in sd)
    # load(filter_config=...) replaces the file's filter settings only
    other = SWBWorldModel.load(path, filter_config=FilterConfig(wrap_x=True))
    assert other.filter_config == FilterConfig(wrap_x=True) and other.config == m.config
    # a filter config the model cannot run is refused at load
    plain = SWBWorldModel(SWBConfig.tiny())
    plain.save(tmp_path / "plain.pt")
    with pytest.raises(ValueError, match="match_carried_first"):
        SWBWorldModel.load(tmp_path / "plain.pt", filter_config=FilterConfig(match_carried_first=True))


def test_a_v1_checkpoint_is_migrated_on_load(tmp_path):
    m = _tiny_model()
    with torch.no_grad():
        m.posterior.mlp[-1].bias.normal_()
    old = _v1_dict(m.config, wrap_x=True, hidden_lineage="own", clamp_position=False, velocity_smoothing=0.8,
                   imagination_keeps_appearance=True, match_carried_first=True, invisibility_counter=False,
                   match_distance_scale=0.5, match_unclaimed_bonus=2.0, match_unclaimed_radius=0.25,
                   imagination_velocity_std=0.02, imagination_velocity_std_y=0.15,  # x and y: (x, y)
                   match_distance_scale_hidden=0.4, match_distance_scale_hidden_y=0.0,  # y = 0: x on both axes
                   reentry_velocity_std=0.3)  # no companion at all: x on both axes
    loaded = SWBWorldModel.load(_save_v1(tmp_path / "v1.pt", m, old))
    assert loaded.config == m.config  # the architecture, null_slot_invisible and match_exclusive included
    assert loaded.filter_config == FilterConfig(
        wrap_x=True, hidden_lineage="own", velocity_smoothing=0.8, imagination_keeps_appearance=True,
        match_carried_first=True, match_distance_scale=0.5, match_unclaimed_bonus=2.0, match_unclaimed_radius=0.25,
        imagination_velocity_std=(0.02, 0.15), match_distance_scale_hidden=(0.4, 0.4), reentry_velocity_std=(0.3, 0.3))
    sd, ld = m.state_dict(), loaded.state_dict()
    assert all(torch.equal(sd[k], ld[k]) for k in sd)
    # saving the migrated model writes a version-2 file that loads the same
    again = SWBWorldModel.load(loaded.save(tmp_path / "v2.pt"))
    assert torch.load(tmp_path / "v2.pt", weights_only=True)["version"] == 2
    assert again.config == loaded.config and again.filter_config == loaded.filter_config


def test_v1_companion_without_its_x_is_off_and_the_defaults_fill_in():
    """In version 1 a ``_y`` companion only acted with its x > 0: alone it is off. A dict without
    the filter fields (an older file) gets FilterConfig's defaults."""
    arch, filt = migrate_v1_config({"num_files": 6, "reentry_velocity_std": 0.0, "reentry_velocity_std_y": 0.5,
                                    "imagination_velocity_std_y": 0.2})
    assert arch == SWBConfig(num_files=6)
    assert filt == FilterConfig()
    assert migrate_v1_config({}) == (SWBConfig(), FilterConfig())
    assert migrate_v1_config({"num_files": 6}) == (SWBConfig(num_files=6), FilterConfig())
    d = {"wrap_x": True, "imagination_velocity_std_y": 0.1}  # the input dict is not changed
    migrate_v1_config(d)
    assert d == {"wrap_x": True, "imagination_velocity_std_y": 0.1}


@pytest.mark.parametrize("field, value", [("compositing", "sum"), ("match_what_scale", 0.5), ("what_from_glimpse", True),
                                          ("dynamics_sees_visibility", False), ("match_distance_mix", 0.2),
                                          ("matched_slot_visible", True)])
def test_a_v1_checkpoint_setting_a_deleted_switch_is_refused_with_its_name(tmp_path, field, value):
    m = _tiny_model()
    path = _save_v1(tmp_path / "v1.pt", m, _v1_dict(m.config, **{field: value}))
    with pytest.raises(ValueError, match=field):
        SWBWorldModel.load(path)
    with pytest.raises(ValueError, match=field):
        migrate_v1_config({field: value})
    # at the value every shipped model used it is simply dropped
    assert SWBWorldModel.load(_save_v1(tmp_path / "ok.pt", m, _v1_dict(m.config))).filter_config == FilterConfig()


def test_a_v1_checkpoint_with_an_unknown_field_is_refused(tmp_path):
    m = _tiny_model()
    with pytest.raises(ValueError, match="no_such_switch"):
        SWBWorldModel.load(_save_v1(tmp_path / "v1.pt", m, _v1_dict(m.config, no_such_switch=1.0)))


def _shipped_swb():
    """(name, path) of every shipped SWB world model checkpoint."""
    try:
        from torchrl_swb.pretrained import checkpoint_path, list_pretrained
        return [(n, checkpoint_path(n)) for n in list_pretrained()]
    except ImportError:  # pragma: no cover - an installation without the pretrained index
        from pathlib import Path
        files = sorted((Path(__file__).resolve().parents[1] / "checkpoints").glob("*.pt"))
        return [(p.stem, p) for p in files
                if torch.load(p, map_location="cpu", weights_only=True).get("format") == "torchrl_swb.SWBWorldModel"]


def _expected_filter(d: dict) -> FilterConfig:
    """The version-1 semantics written out apart from migrate_v1_config: a moved field keeps its
    value (the default when the file has none); a pair is (x, y), y = 0 meaning x, and off when x is 0."""
    moved = {f.name for f in dataclasses.fields(FilterConfig)} - set(PAIRS) - {"visibility_from_match"}
    kw = {k: d[k] for k in moved if k in d}
    for name in PAIRS:
        x, y = float(d.get(name, 0.0)), float(d.get(name + "_y", 0.0))
        kw[name] = (x, y if y > 0 else x) if x > 0 else (0.0, 0.0)
    return FilterConfig(**kw)


SHIPPED = _shipped_swb()


def test_the_shipped_swb_checkpoints_are_found():
    names = [n for n, _ in SHIPPED]
    assert "branching_sprites" in names and len(names) >= 3


@pytest.mark.parametrize("name, path", SHIPPED, ids=[n for n, _ in SHIPPED])
def test_every_shipped_checkpoint_loads_with_its_migrated_filter_config(name, path):
    raw = torch.load(path, map_location="cpu", weights_only=True)
    model = SWBWorldModel.load(path)
    if raw["version"] == 1:
        arch, filt = migrate_v1_config(raw["config"])
        assert model.config == arch and model.filter_config == filt
        assert model.filter_config == _expected_filter(raw["config"])
    else:
        assert model.filter_config == FilterConfig.from_dict(raw["filter_config"])
    sd = model.state_dict()
    assert sd.keys() == raw["state_dict"].keys() and all(torch.equal(sd[k], raw["state_dict"][k]) for k in sd)
    # the model runs under it
    assert model.belief_filter().filter_config == model.filter_config


def test_branching_sprites_filter_config_is_the_one_chosen_for_its_world():
    path = dict(SHIPPED)["branching_sprites"]
    fc = SWBWorldModel.load(path).filter_config
    assert fc.wrap_x is True and fc.hidden_lineage == "own"
    assert fc.imagination_velocity_std == (0.02, 0.15)
    assert fc.match_distance_scale_hidden == (0.15, 1.0)
    assert fc.reentry_velocity_std == (0.3, 0.3)  # its y companion was 0: the x value on both axes
    assert fc.visibility_from_match is False


@pytest.mark.parametrize("bad", ["33", b"12", (True, True), (0.1, "0.2"), (0.1, 0.2, 0.3), None])
def test_pair_fields_refuse_strings_booleans_and_wrong_lengths(bad):
    with pytest.raises(ValueError, match="imagination_velocity_std"):
        FilterConfig(imagination_velocity_std=bad)


def test_numpy_scalars_are_numbers_and_booleans_are_not():
    import numpy as np

    assert FilterConfig(imagination_velocity_std=np.float32(0.5)).imagination_velocity_std == (0.5, 0.5)
    assert FilterConfig(match_distance_scale=np.float32(0.5)).match_distance_scale == 0.5
    with pytest.raises(ValueError, match="velocity_smoothing"):
        FilterConfig(velocity_smoothing=False)


def test_a_version_2_file_without_its_filter_config_is_refused_by_name(tmp_path):
    import torch

    from torchrl_swb import SWBConfig, SWBWorldModel

    model = SWBWorldModel(SWBConfig.tiny())
    path = model.save(tmp_path / "m.pt")
    ckpt = torch.load(path, weights_only=True)
    del ckpt["filter_config"]
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match="filter_config"):
        SWBWorldModel.load(path)
