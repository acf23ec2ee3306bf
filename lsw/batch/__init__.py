"""Many sequences x configurations as one batch (``lsw batch``): SPEC parsing (lsw.batch.spec), the job
function (lsw.batch.job: ``lsw run`` + ``lsw eval`` into a job folder), the local process pool
(lsw.batch.local) and the Ray executor (lsw.batch.ray_executor, optional extra ``lsw[ray]``), the
result table (lsw.batch.table) and the driver tying them together (lsw.batch.driver.run_batch).

Layer: above lsw.slam / lsw.eval / lsw.io, below lsw.cli (only lsw.cli.batch imports it)."""
