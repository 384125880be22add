"""The fall reflex: a per-stance keyframe schedule of joint-target offsets (``controller``), its configuration
(``config``), the cross-entropy search over batched MJX falls (``search``), the search as a run (``training``) and
the assembly of one reflex from several runs (``merge``). Its numpy deployment is ``fallmace.deploy.reflex``."""
