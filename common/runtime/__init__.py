"""The service runtime: settings, the Service base class, the process entry, the supervisor."""

from common.runtime.service import Service, serve
from common.runtime.settings import ServiceSettings, load_settings

__all__ = ["Service", "ServiceSettings", "load_settings", "serve"]
