from rwm_lab.config.process import configure_process

# What every entry point of the lab does: one BLAS and one torch thread (the per-step networks
# are tiny, and more threads only add contention on 2 cores), denormals flushed.
configure_process()
