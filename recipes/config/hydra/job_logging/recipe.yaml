# The recipes' logging: the console shows the messages alone (they are the run's report), the run folder's
# <job>.log keeps them with time, logger and level.
version: 1
formatters:
  message:
    format: '%(message)s'
  detailed:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: message
    stream: ext://sys.stdout
  file:
    class: logging.FileHandler
    formatter: detailed
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
disable_existing_loggers: false
