"""CloSET model code, in data-flow order: ``ops`` (LBS, sampling, frames) -> ``body`` (body models) ->
``data`` (datasets, synthesis) -> ``network`` -> ``train`` / ``eval``."""
