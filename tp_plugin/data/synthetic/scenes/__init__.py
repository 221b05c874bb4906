"""Scene kinds of the synthetic world: registered components (tp_plugin.registries.SCENES).

Each kind is a module here with a config (a `SceneKindConfig`: a mixture `weight` and the kind's
options) and a builder returning a `SceneGenerator`; `tp_plugin.data` registers them lazily, so a kind
is imported when a dataset first uses it. A user adds a kind by registering one more entry (in code,
or through the `tp_plugin.scenes` entry-point group) and naming it in `SyntheticConfig.scenes`:

    {"type": "synthetic", "scenes": [{"type": "junction", "weight": 0.5}, {"type": "my_kind", "weight": 0.5}]}

`SceneMixture` turns the dataset's list into one generator that picks a kind per scene by weight.
"""

from .base import PopulatedConfig, SceneGenerator, SceneKindConfig
from .mixture import SceneMixture

__all__ = ["PopulatedConfig", "SceneGenerator", "SceneKindConfig", "SceneMixture"]
