"""pipeline.config.Config: the one to_dict / from_dict / replace of the configuration dataclasses."""
import json
from dataclasses import dataclass, field

import pytest

from model.arl import ARLConfig
from model.config import SpeakerConfig, TrainConfig
from model.reward import RewardConfig
from pipeline.config import Config
from pipeline.perception.detection.train import TrainConfig as DetectorTrainConfig
from pipeline.world.generate import WorldConfig, WorldConfigError

CONFIGS = [SpeakerConfig(), SpeakerConfig.paper(), SpeakerConfig.paper("envdrop"), TrainConfig(), TrainConfig.paper(),
           ARLConfig(), ARLConfig.paper("cnn"), RewardConfig.paper(), WorldConfig.large(seed=3),
           DetectorTrainConfig(model_kwargs={"trainable_layers": 3})]


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: type(c).__module__ + "." + type(c).__name__)
def test_json_round_trip(cfg):
    d = cfg.to_dict()
    back = type(cfg).from_dict(json.loads(json.dumps(d)))  # through JSON: tuples come back as lists
    assert back == cfg and back.to_dict() == d


@dataclass(frozen=True)
class _Inner(Config):
    widths: tuple = (2, 3)


@dataclass(frozen=True)
class _Outer(Config):
    inner: _Inner = field(default_factory=_Inner)
    pair: tuple = (1.0, 2.0)
    opt: int | None = None
    n: int = 1

    def __post_init__(self):
        if self.n < 1:
            raise ValueError(f"_Outer.n: expected >= 1, got {self.n}")


def test_nested_tuples_and_missing_keys():
    o = _Outer(inner=_Inner((4, 5, 6)), pair=(0.5, 0.25))
    d = o.to_dict()
    assert d == {"inner": {"widths": [4, 5, 6]}, "pair": [0.5, 0.25], "opt": None, "n": 1}
    assert _Outer.from_dict(d) == o
    assert _Outer.from_dict({}) == _Outer()  # a missing key takes the default
    assert _Outer.from_dict({"inner": {"widths": [7]}}).inner == _Inner((7,))
    d["inner"]["widths"].append(9)  # to_dict returns copies
    assert o.inner.widths == (4, 5, 6)


def test_unknown_keys_are_refused_by_name():
    with pytest.raises(ValueError, match=r"_Outer: unknown field\(s\) \['colour'\]; known: \['inner', 'n', 'opt', 'pair'\]"):
        _Outer.from_dict({"n": 2, "colour": "red"})
    with pytest.raises(ValueError, match=r"_Inner: unknown field\(s\) \['width'\]"):
        _Outer.from_dict({"inner": {"width": [1]}})
    with pytest.raises(ValueError, match="expected a mapping"):
        _Outer.from_dict([("n", 2)])
    with pytest.raises(ValueError, match=r"SpeakerConfig: unknown field\(s\) \['hiden'\]"):
        SpeakerConfig.from_dict({"hiden": 12})
    with pytest.raises(WorldConfigError, match=r"unknown field\(s\) \['n_houses'\]"):  # the class's own error
        WorldConfig.from_dict({"n_houses": 3})


def test_replace_validates_again():
    assert _Outer().replace(n=3).n == 3
    with pytest.raises(ValueError, match="_Outer.n"):
        _Outer().replace(n=0)
    with pytest.raises(ValueError, match="SpeakerConfig.arch"):
        SpeakerConfig().replace(arch="transformer")
    mutable = DetectorTrainConfig()
    assert mutable.replace(lr=0.5).lr == 0.5 and mutable.lr == 1e-3
