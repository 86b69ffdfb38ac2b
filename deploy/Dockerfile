# The bicnet image: one image for every service (demo today; replay, learner, actors with the next issues).
FROM python:3.11-slim
WORKDIR /app
# The CPU build of torch keeps the image small; a GPU learner image overrides this index.
RUN pip install --no-cache-dir "torch>=2.4,<2.13.1" --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY combat combat
COPY bicnet bicnet
COPY actors actors
COPY replay replay
COPY learner learner
COPY proto proto
RUN pip install --no-cache-dir .
ENTRYPOINT ["bicnet"]
CMD ["up"]
