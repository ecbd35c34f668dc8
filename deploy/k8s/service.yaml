# irvs-service: stateless replicas behind one Service; the HPA below scales them on CPU (the sampler is CPU-bound).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: irvs-service
  labels:
    app.kubernetes.io/name: irvs-service
    app.kubernetes.io/part-of: irvs
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: irvs-service
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: irvs-service
        app.kubernetes.io/part-of: irvs
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # SIGTERM stops intake; everything accepted is served or answered 503 by the drain deadline
      # (IRVS_DRAIN_TIMEOUT_S, 30 s), and the process exits within 2 s of it: preStop 5 s + 30 s + 2 s < 45 s.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: irvs-service
          image: irvs-service:0.1.0
          imagePullPolicy: IfNotPresent
          # The volume is a model repository (docs/deploy.md): kitchen.onnx is version 1 of kitchen; a folder
          # kitchen/VERSION/model.onnx copied in is loaded, warmed up and switched to while the replica serves.
          args: ["--model-repository", "/models", "--model-control-mode", "poll"]
          env:
            # Replicas join the Zenoh router; robots and sims connect there too.
            - name: IRVS_ZENOH_CONNECT
              value: tcp/irvs-zenoh-router:7447
            # One sampler thread per core of the CPU limit (the default reads the same limit from the cgroup).
            - name: IRVS_THREADS
              value: "2"
            # One shutdown deadline: answer or 503 everything by then. The grace period below (45 s) covers the
            # preStop pause (5 s), this deadline (30 s) and the exit (under 2 s more).
            - name: IRVS_DRAIN_TIMEOUT_S
              value: "30"
            # With the API key set, Zenoh peers that connect to a replica directly log in as user "irvs" with
            # the key as password (the image's default, spelled out here); the router is the gate for the rest.
            - name: IRVS_ZENOH_REQUIRE_LOGIN
              value: "1"
            - name: IRVS_API_KEY
              valueFrom:
                secretKeyRef:
                  name: irvs-api-key
                  key: api-key
                  optional: true
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            # The health probes' own listener (the image's IRVS_HEALTH_PORT): no traffic on http can starve it;
            # the Service does not route to it.
            - name: probes
              containerPort: 8001
              protocol: TCP
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          # Loading and the warm-up call may take a while for a large net; liveness waits for this.
          startupProbe:
            httpGet:
              path: /healthz
              port: probes
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: probes
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: probes
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # Let the endpoints controller take the pod out of the Service before SIGTERM arrives.
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: irvs-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
---
apiVersion: v1
kind: Service
metadata:
  name: irvs-service
  labels:
    app.kubernetes.io/name: irvs-service
    app.kubernetes.io/part-of: irvs
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: irvs-service
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
---
# Voluntary disruptions (node drains) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: irvs-service
  labels:
    app.kubernetes.io/part-of: irvs
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: irvs-service
