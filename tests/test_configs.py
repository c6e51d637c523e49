"""Stage configs: frozen, their shared blocks flat in the saved JSON, replayed as saved."""
import dataclasses

import pytest

from decoupled_gaussian.bench.baselines import VRGSConfig
from decoupled_gaussian.configs import GeometryRates, PhotometricFit, config_from_json
from decoupled_gaussian.prepare.config import PrepareConfig
from decoupled_gaussian.presets import RunSize
from decoupled_gaussian.restore.config import DecoupleConfig
from decoupled_gaussian.segment.config import SegmentConfig
from decoupled_gaussian.simulate.config import parse_config
from decoupled_gaussian.simulate.video import RenderOptions
from decoupled_gaussian.support import SupportSearch
from decoupled_gaussian.synthetic.config import SceneConfig


def test_configs_are_frozen():
    size, sim = RunSize(), parse_config({"material": "jelly", "melting": {"start_time": 0, "end_time": 1, "E_end": 1}})
    configs = [size.prepare_config(), size.prepare_config().densify, size.prepare_config().triangulate,
               size.segment_config(), size.decouple_config(), VRGSConfig(), SceneConfig(), size,
               sim, sim.camera, sim.options, sim.materials[0], sim.materials[0].melting, RenderOptions()]
    for config in configs:
        name = dataclasses.fields(config)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(config, name, getattr(config, name))


PHOTOMETRIC = {"lr_opacity": 0.02, "sh_degree": 1}


@pytest.mark.parametrize("cls, blocks, changes", [(PrepareConfig, (PhotometricFit, GeometryRates), PHOTOMETRIC),
                                                  (DecoupleConfig, (PhotometricFit,), PHOTOMETRIC),
                                                  (VRGSConfig, (PhotometricFit, GeometryRates), PHOTOMETRIC),
                                                  (SegmentConfig, (SupportSearch,), {"footprint_scale": 2.0})])
def test_shared_blocks_stay_flat_in_the_saved_json_and_replay(cls, blocks, changes):
    shared = {f.name for block in blocks for f in dataclasses.fields(block)}
    config = dataclasses.replace(cls(), **changes)
    saved = dataclasses.asdict(config)
    assert shared <= set(saved) and not any(isinstance(saved[k], dict) for k in shared)
    assert config_from_json(cls, saved, "config") == config


def test_a_stage_changes_a_copy_of_the_prepare_config():
    config = PrepareConfig()
    filled = config.with_dataset_defaults({"background": [1, 1, 1], "fixed_exposure": True})
    assert (filled.background, filled.exposure) == ((1.0, 1.0, 1.0), False)
    assert (config.background, config.exposure) == (None, None)
    given = PrepareConfig(background=(0.0, 0.5, 0.0), exposure=True).with_dataset_defaults({"fixed_exposure": True})
    assert (given.background, given.exposure) == ((0.0, 0.5, 0.0), True)
    assert PrepareConfig().with_dataset_defaults({}).background == (0.0, 0.0, 0.0)
