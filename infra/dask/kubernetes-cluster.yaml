# Example DaskCluster for the dask-kubernetes operator (untested here: no Kubernetes on the development
# machines). `kubectl apply -f infra/dask/kubernetes-cluster.yaml`, then
#   piv3etl ingest /data/captures --store /data/store --dask-address tcp://piv3etl-scheduler.<ns>:8786
# The image is infra/docker/Dockerfile; /data must be a shared volume (ReadWriteMany).
apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: piv3etl
spec:
  worker:
    replicas: 8
    spec:
      containers:
        - name: worker
          image: piv3etl:latest
          args: [dask, worker, --name, $(DASK_WORKER_NAME), --nthreads, "1", --dashboard-address, "8788"]
          env:
            - {name: DASK_CONFIG, value: /app/infra/dask}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "1", memory: 3Gi}
          volumeMounts: [{name: data, mountPath: /data}]
      volumes: [{name: data, persistentVolumeClaim: {claimName: piv3etl-data}}]
  scheduler:
    spec:
      containers:
        - name: scheduler
          image: piv3etl:latest
          args: [dask, scheduler]
          env:
            - {name: DASK_CONFIG, value: /app/infra/dask}
          ports: [{name: tcp-comm, containerPort: 8786}]
    service:
      type: ClusterIP
      selector: {dask.org/cluster-name: piv3etl, dask.org/component: scheduler}
      ports: [{name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}]
