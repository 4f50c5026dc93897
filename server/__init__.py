"""The server: plugin host, per-asset pipelines, replay, ingest, state store and metrics.

Re-exported here: what an embedding application or a test needs to run
detectors offline (`PluginHost`, `AssetPipeline`, the pipeline configuration)
or a whole server in-process (`ServerApp`, `load_server_config`).
"""

from gearwatch.server.app import ServerApp
from gearwatch.server.config import ServerConfig, load_server_config
from gearwatch.server.pipeline import AssetPipeline, Scored
from gearwatch.server.pipeline_config import DetectorSpec, PipelineConfig
from gearwatch.server.plugin_host import PluginError, PluginHost

__all__ = [
    "AssetPipeline",
    "DetectorSpec",
    "PipelineConfig",
    "PluginError",
    "PluginHost",
    "Scored",
    "ServerApp",
    "ServerConfig",
    "load_server_config",
]
